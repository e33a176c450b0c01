"""Routes along the trails and how the robot drives them.

A route is a walk on the trail graph (no U-turns, turns at junctions of at most `max_turn_deg`,
preferring trails other routes have not driven yet), cut at a drawn length. The driven path rounds
the corners at junctions and wanders slowly around the trail centreline; the speed profile is limited
by a cruise speed that drifts along the route, by the lateral acceleration in curves, and by the
forward acceleration and braking limits, starting and ending at rest. Frames are sampled at the
camera rate.

Splits: `train` routes and `seen_test` routes drive trails of the train region (seen-test routes only
trails some train route drives), `unseen_test` routes trails of the unseen region only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.ndimage import gaussian_filter1d, maximum_filter1d

from bevpf_core.data.world.presets import DriveConfig
from bevpf_core.data.world.raster import stream_rng
from bevpf_core.data.world.trails import REGION_TRAIN, REGION_UNSEEN, TrailNetwork

__all__ = ["SPLITS", "Route", "Split", "drive_path", "plan_routes"]

Split = Literal["train", "seen_test", "unseen_test"]
SPLITS: tuple[Split, ...] = ("train", "seen_test", "unseen_test")

_PATH_STEP_M = 0.5
_CORNER_SIGMA_M = 5.0
_OFFSET_CORRELATION_M = 25.0
_CRUISE_CORRELATION_M = 60.0
_CRUISE_WANDER_FRAC = 0.12
_TANGENT_BASE_M = 8.0
_MAX_WALK_TRIES = 300
_CORNER_MARGIN_M = 40.0  # extra centreline walked, as rounding the corners shortens the driven path


@dataclass(frozen=True)
class Route:
    """One drive through the world.

    Attributes:
        name: e.g. "route_03".
        split: "train", "seen_test" or "unseen_test".
        trails: the trail indices driven, in order (a trail may appear twice).
        path_xy: (P, 2) float64 world-local driven path, 0.5 m apart.
        t_s: (F,) float64 frame times from the start of the route, at the camera rate.
        pose_local: (F, 3) float64 world-local (x, y, θ) of the robot at each frame.
        speed_mps: (F,) float64 speed at each frame.
        length_m: length of the driven path.
    """

    name: str
    split: Split
    trails: tuple[int, ...]
    path_xy: np.ndarray
    t_s: np.ndarray
    pose_local: np.ndarray
    speed_mps: np.ndarray
    length_m: float

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])


def _direction(p: np.ndarray, at_start: bool) -> np.ndarray:
    """Unit direction of a polyline over its first (or last) few metres."""
    k = min(len(p) - 1, int(_TANGENT_BASE_M))
    d = p[k] - p[0] if at_start else p[-1] - p[-1 - k]
    return d / max(np.linalg.norm(d), 1e-9)


def _walk(
    net: TrailNetwork,
    allowed: np.ndarray,
    usage: np.ndarray,
    target_m: float,
    min_m: float,
    max_turn_rad: float,
    rng: np.random.Generator,
) -> list[tuple[int, int]] | None:
    """A walk of (trail, from-junction) steps of at least `target_m`, or None at a premature dead end."""
    lengths = net.lengths_m
    choices = np.flatnonzero(allowed)
    weights = 1.0 / (1.0 + usage[choices]) ** 2
    edge = int(rng.choice(choices, p=weights / weights.sum()))
    start = int(net.edges[edge, rng.integers(2)])
    steps = [(edge, start)]
    node = net.other_end(edge, start)
    total = float(lengths[edge])
    in_route = np.zeros(len(lengths))
    in_route[edge] = 1
    while total < target_m:
        incoming = _direction(net.oriented(edge, steps[-1][1]), at_start=False)
        options, scores = [], []
        for f in net.incident(node):
            if f == edge or not allowed[f]:
                continue
            out = _direction(net.oriented(f, node), at_start=True)
            turn = np.arccos(np.clip(incoming @ out, -1.0, 1.0))
            if turn > max_turn_rad:
                continue
            options.append(f)
            scores.append((1.0 + np.cos(turn)) / (1.0 + usage[f] + 3.0 * in_route[f]) ** 2)
        if not options:
            return steps if total >= min_m else None
        scores = np.asarray(scores)
        edge = int(options[rng.choice(len(options), p=scores / scores.sum())])
        steps.append((edge, node))
        in_route[edge] += 1
        node = net.other_end(edge, node)
        total += float(lengths[edge])
    return steps


def _resample(path: np.ndarray, step_m: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    path = path[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    s_new = np.arange(0.0, s[-1], step_m)
    return np.stack([np.interp(s_new, s, path[:, 0]), np.interp(s_new, s, path[:, 1])], axis=1)


def _smooth_noise(count: int, correlation_samples: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean, unit-std smooth noise of `count` samples (Gaussian-filtered white noise)."""
    pad = int(3 * correlation_samples) + 1
    x = gaussian_filter1d(rng.standard_normal(count + 2 * pad), correlation_samples)[pad:-pad]
    x -= x.mean()
    return x / max(x.std(), 1e-12)


def drive_path(
    centreline: np.ndarray,
    config: DriveConfig,
    rate_hz: float,
    rng: np.random.Generator,
    length_m: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Drive along a trail centreline: rounded corners, lateral wander, speed profile, frame sampling.

    Args:
        centreline: (K, 2) world-local polyline of the trails driven.
        config: speeds, accelerations and the lateral offset.
        rate_hz: frame rate.
        rng: the route's random stream.
        length_m: stop after driving this far (default: the whole centreline).

    Returns:
        path_xy (P, 2) driven path 0.5 m apart, t_s (F,), pose_local (F, 3), speed_mps (F,).
    """
    path = _resample(centreline, _PATH_STEP_M)
    sigma = _CORNER_SIGMA_M / _PATH_STEP_M
    path = np.stack([gaussian_filter1d(path[:, i], sigma, mode="nearest") for i in range(2)], axis=1)
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    offset = config.lateral_offset_m * _smooth_noise(len(path), _OFFSET_CORRELATION_M / _PATH_STEP_M, rng)
    path = _resample(path + offset[:, None] * normal, _PATH_STEP_M)
    if length_m is not None:
        path = path[: int(length_m / _PATH_STEP_M) + 1]

    heading = np.unwrap(np.arctan2(*np.gradient(path, axis=0)[:, ::-1].T))
    # The speed limit looks 1 m ahead and behind, so frames between path samples respect it too.
    curvature = maximum_filter1d(np.abs(np.gradient(heading)) / _PATH_STEP_M, int(2.0 / _PATH_STEP_M) + 1)
    cruise = rng.uniform(*config.cruise_speed_mps) * (
        1.0 + _CRUISE_WANDER_FRAC * _smooth_noise(len(path), _CRUISE_CORRELATION_M / _PATH_STEP_M, rng)
    )
    v = np.minimum(cruise, np.sqrt(config.lat_accel_mps2 / np.maximum(curvature, 1e-6)))
    v[0] = 0.0
    v[-1] = 0.0
    for i in range(1, len(v)):  # accelerate
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2.0 * config.accel_mps2 * _PATH_STEP_M))
    for i in range(len(v) - 2, -1, -1):  # brake
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2.0 * config.decel_mps2 * _PATH_STEP_M))
    s = np.arange(len(path)) * _PATH_STEP_M
    t = np.concatenate([[0.0], np.cumsum(2.0 * _PATH_STEP_M / np.maximum(v[:-1] + v[1:], 1e-6))])
    t_frames = np.arange(0.0, t[-1], 1.0 / rate_hz)
    s_frames = np.interp(t_frames, t, s)
    pose = np.stack(
        [np.interp(s_frames, s, path[:, 0]), np.interp(s_frames, s, path[:, 1]), np.interp(s_frames, s, heading)],
        axis=1,
    )
    pose[:, 2] = (pose[:, 2] + np.pi) % (2.0 * np.pi) - np.pi
    return path, t_frames, pose, np.interp(s_frames, s, v)


def _centreline(net: TrailNetwork, steps: list[tuple[int, int]], length_m: float) -> np.ndarray:
    parts = [net.oriented(e, a) for e, a in steps]
    line = np.concatenate([parts[0]] + [p[1:] for p in parts[1:]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    cut = int(np.searchsorted(s, length_m)) + 1
    return line[: max(cut, 2)]


def plan_routes(net: TrailNetwork, config: DriveConfig, rate_hz: float, seed: int) -> list[Route]:
    """All routes of a world: train first, then seen-test, then unseen-test.

    Each route draws from its own random stream (`route/<index>`), so the routes and their frames
    do not depend on the order in which they are rendered.

    Raises:
        ValueError: when a region's trails cannot hold a route of the minimum length without a U-turn.
    """
    usage = np.zeros(len(net.edges))
    train_region = net.edge_region == REGION_TRAIN
    unseen_region = net.edge_region == REGION_UNSEEN
    plan: list[Split] = (
        ["train"] * config.num_train + ["seen_test"] * config.num_seen_test + ["unseen_test"] * config.num_unseen_test
    )
    routes = []
    unseen_usage = np.zeros(len(net.edges))
    for index, split in enumerate(plan):
        rng = stream_rng(seed, f"route/{index}")
        if split == "train":
            allowed, weights = train_region, usage
        elif split == "seen_test":
            allowed, weights = train_region & (usage > 0), np.zeros(len(net.edges))
        else:
            allowed, weights = unseen_region, unseen_usage
        if not allowed.any():
            raise ValueError(f"routes: no trails available for a {split} route (route {index})")
        target = rng.uniform(*config.length_m)
        steps = None
        for _ in range(_MAX_WALK_TRIES):
            steps = _walk(
                net,
                allowed,
                weights,
                target + _CORNER_MARGIN_M,
                config.length_m[0] + _CORNER_MARGIN_M,
                np.radians(config.max_turn_deg),
                rng,
            )
            if steps is not None:
                break
        if steps is None:
            raise ValueError(
                f"routes: the {split} trails hold no route of {config.length_m[0]:.0f} m without a U-turn "
                f"(route {index}); use shorter routes, a lower max_turn_deg or more trails"
            )
        trails = tuple(e for e, _ in steps)
        for e in trails:
            weights[e] += 1
        centreline = _centreline(net, steps, target + _CORNER_MARGIN_M)
        path, t_s, pose, speed = drive_path(centreline, config, rate_hz, rng, length_m=target)
        length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
        routes.append(Route(f"route_{index:02d}", split, trails, path, t_s, pose, speed, length))
    return routes
