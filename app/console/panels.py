"""The console's image panels: what the filter sees at the current frame, rendered to PNG with OpenCV.

Six panels (`PANEL_NAMES`), each a pure function of the session's current snapshot:

- ``rgb``: the onboard colour image.
- ``depth``: the depth image, colour-mapped (near = warm), invalid pixels black, with a range bar.
- ``bev_c``: the BEV distinctiveness sigmoid(C) (viridis), cells without lifted points grey; the robot
  sits at the bottom-centre, looking up.
- ``bev_g``: the BEV matching features G, projected to RGB by PCA, invalid cells grey.
- ``aerial_f``: the aerial feature map F of the crop the particles were scored on, PCA → RGB, with the
  particles (coloured by weight), the estimate and the ground truth drawn on it.
- ``likelihood``: the relative likelihood exp(α·(s − s_max)/τ_s) of a grid of positions over the crop
  at the estimate's heading, scored with `BevPatchNet.score` exactly as the filter scores particles,
  drawn as its grid cells (no interpolation: what was scored is what is shown), with the estimate and
  the ground truth marked.

G and F are projected with ONE PCA basis fitted on the unit-normalised aerial features (the score is a
cosine), so a BEV patch and the aerial patch it matches show the same colours.

Convention:
    Images are (H, W, 3) uint8 RGB until `encode_png`. Aerial panels are north-up like the crop
    (row 0 north); BEV panels are robot-up (row 0 the farthest ahead, columns to the robot's right,
    `bevpf_core.networks.bev_grid`). Poses are map-local (UTM − `GeoMap.origin_utm`), metres / radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor

from bevpf_core.localization.feature_cache import AerialFeatures
from bevpf_core.localization.observation import BevObservation
from bevpf_core.networks.model import BevOutput

__all__ = [
    "LIKELIHOOD_WORK_BUDGET",
    "PANEL_NAMES",
    "FeatureBasis",
    "LikelihoodGrid",
    "aerial_features_panel",
    "bev_features_panel",
    "depth_panel",
    "distinctiveness_panel",
    "encode_png",
    "feature_basis",
    "features_to_rgb",
    "likelihood_grid",
    "likelihood_grid_side",
    "likelihood_panel",
    "message_panel",
    "render_panel",
    "rgb_panel",
    "weight_colors",
    "weight_ramp",
]

PANEL_NAMES: tuple[str, ...] = ("rgb", "depth", "bev_c", "bev_g", "aerial_f", "likelihood")
PANEL_SIDE_PX = 288
"""Target side of the square panels (BEV, aerial), and the width of the camera panels, pixels."""
LIKELIHOOD_WORK_BUDGET = 12_000_000
"""Poses × scored BEV cells × feature channels per likelihood panel. One such product cost ≈ 5 ns on one
CPU thread (lite model: 256 poses × 2745 valid cells × 16 channels in 63 ms), so the panel stays
under ~100 ms at any model size; the grid gets coarser where the BEV is larger."""
_INVALID_GREY = (72, 72, 72)
_BACKGROUND = (24, 27, 31)
_TEXT = (225, 228, 232)
_ESTIMATE_COLOR = (255, 255, 255)
_GT_COLOR = (60, 220, 90)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


# ------------------------------------------------------------------------------------------ entry point


def render_panel(name: str, snapshot: Any, session: Any) -> bytes:
    """The PNG of one panel for a session snapshot.

    Args:
        name: one of `PANEL_NAMES`.
        snapshot: an `app.console.snapshot.SessionSnapshot` (reads `frame`, `result`, `aerial`, `params`).
        session: the `ConsoleSession` (reads `geomap`, and `net` for the likelihood).

    Returns:
        PNG bytes. Panels whose inputs the snapshot lacks (no frame yet, a method without a learned
        BEV) show a short message instead.

    Raises:
        ValueError: `name` is not a panel.
    """
    if name not in PANEL_NAMES:
        raise ValueError(f"unknown panel {name!r}; panels: {', '.join(PANEL_NAMES)}")
    frame = snapshot.frame
    if name in ("rgb", "depth"):
        if frame is None:
            return encode_png(message_panel("no frame yet"))
        return encode_png(rgb_panel(frame.rgb) if name == "rgb" else depth_panel(frame.depth_m))

    result = snapshot.result
    observation = None if result is None else result.observation
    if not isinstance(observation, BevObservation):
        text = "not initialised" if result is None else "no learned BEV for this method"
        return encode_png(message_panel(text, square=True))
    bev = observation.bev
    aerial: AerialFeatures | None = snapshot.aerial
    if name == "bev_c":
        return encode_png(distinctiveness_panel(bev))
    if name == "bev_g":  # the basis of the aerial features when there are some, so the colours match
        basis = feature_basis(aerial.F) if aerial is not None else feature_basis(bev.G, bev.valid)
        return encode_png(bev_features_panel(bev, basis))
    if aerial is None:
        return encode_png(message_panel("no aerial crop yet", square=True))

    geomap = session.geomap
    estimate = _local_pose(result.pose_utm, geomap)
    gt = None if result.gt_pose_utm is None else _local_pose(result.gt_pose_utm, geomap)
    if name == "aerial_f":
        particles = result.particles
        return encode_png(
            aerial_features_panel(
                aerial,
                feature_basis(aerial.F),
                None if particles is None else particles.poses.detach().cpu().double().numpy(),
                None if particles is None else particles.log_weights.detach().cpu().double().numpy(),
                estimate,
                gt,
            )
        )
    net = session.net
    if net is None:
        return encode_png(message_panel("no network loaded", square=True))
    grid = likelihood_grid(net, bev, aerial, float(estimate[2]))
    alpha = 1.0 if result.alpha is None else float(result.alpha)
    return encode_png(likelihood_panel(grid, aerial, estimate, gt, tau_s=float(snapshot.params.tau_s), alpha=alpha))


def _local_pose(pose_utm: np.ndarray, geomap: Any) -> np.ndarray:
    """(3,) UTM pose → (3,) map-local pose (float64)."""
    pose = np.asarray(pose_utm, dtype=np.float64)
    return np.array([*geomap.utm_to_local(pose[:2]), pose[2]])


def encode_png(image_rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB → PNG bytes.

    zlib level 6: ~10 % smaller than level 1 for ~7 ms more per camera panel; the panels cross the
    robot's Wi-Fi, which is scarcer than the CPU (level 9 saves 2 % more for 4× the time).
    """
    image = np.ascontiguousarray(np.asarray(image_rgb, dtype=np.uint8)[..., ::-1])
    ok, data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:  # OpenCV reports failure without a reason; the shape is the only thing that can be wrong
        raise ValueError(f"could not encode a panel of shape {image.shape} as PNG")
    return data.tobytes()


def message_panel(text: str, *, square: bool = False) -> np.ndarray:
    """A dark panel with one line of centred text (for panels without data), (H, W, 3) uint8."""
    height = PANEL_SIDE_PX if square else PANEL_SIDE_PX * 3 // 4
    image = np.full((height, PANEL_SIDE_PX, 3), _BACKGROUND, dtype=np.uint8)
    (w, h), _ = cv2.getTextSize(text, _FONT, 0.5, 1)
    cv2.putText(image, text, ((PANEL_SIDE_PX - w) // 2, (height + h) // 2), _FONT, 0.5, (150, 156, 164), 1, cv2.LINE_AA)
    return image


# ------------------------------------------------------------------------------------------ ground images


def rgb_panel(rgb: np.ndarray) -> np.ndarray:
    """The onboard image scaled to the panel width.

    Args:
        rgb: (H, W, 3) uint8 RGB.

    Returns:
        (H' + 22, PANEL_SIDE_PX, 3) uint8 RGB: the image above a caption with its size.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be an (H, W, 3) uint8 image, got {rgb.shape} {rgb.dtype}")
    return _with_caption(_fit_width(rgb, cv2.INTER_AREA), f"{rgb.shape[1]} x {rgb.shape[0]} px")


def depth_panel(depth_m: np.ndarray, *, max_depth_m: float | None = None) -> np.ndarray:
    """The depth image colour-mapped (turbo, near = red, far = blue), invalid pixels black, with a range bar.

    Args:
        depth_m: (H, W) float metres; 0, negative or non-finite = invalid.
        max_depth_m: the far end of the colour range; default the 98th percentile of the valid depths.

    Returns:
        (H' + 36, PANEL_SIDE_PX, 3) uint8 RGB: the image above its legend.
    """
    depth = np.asarray(depth_m, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth_m must be an (H, W) array, got shape {depth.shape}")
    valid = np.isfinite(depth) & (depth > 0)
    if max_depth_m is None:
        max_depth_m = float(np.percentile(depth[valid], 98)) if valid.any() else 1.0
    max_depth_m = max(float(max_depth_m), 1e-3)
    t = np.clip(np.where(valid, depth, 0.0) / max_depth_m, 0.0, 1.0)
    image = _colormap(1.0 - t, cv2.COLORMAP_TURBO)
    image[~valid] = 0
    image = _fit_width(image, cv2.INTER_NEAREST)
    return _with_colorbar(
        image, cv2.COLORMAP_TURBO, "0 m", f"{max_depth_m:.0f} m", reverse=True,
        caption=f"{valid.mean():.0%} of the pixels valid (black: invalid)",
    )


# ------------------------------------------------------------------------------------------ BEV


def distinctiveness_panel(bev: BevOutput) -> np.ndarray:
    """sigmoid(C) of the first frame of a `BevOutput` (viridis over [0, 1]), invalid cells grey.

    Returns:
        (S + 36, S, 3) uint8 RGB above its legend, S ≈ `PANEL_SIDE_PX` (an integer multiple of the BEV
        side), robot-up.
    """
    c = torch.sigmoid(bev.C_logits[0, 0].detach().float()).cpu().numpy()  # (H_b, W_b)
    valid = bev.valid[0, 0].detach().cpu().numpy().astype(bool)
    image = _colormap(c, cv2.COLORMAP_VIRIDIS)
    image[~valid] = _INVALID_GREY
    image = _upscale(image)
    _draw_robot_marker(image)
    return _with_colorbar(
        image, cv2.COLORMAP_VIRIDIS, "0", "1  sigmoid(C)", caption=f"{valid.mean():.0%} of the cells valid (grey: empty)"
    )


def bev_features_panel(bev: BevOutput, basis: FeatureBasis) -> np.ndarray:
    """G of the first frame of a `BevOutput` through a PCA basis to RGB, invalid cells grey, robot-up.

    Returns:
        (S + 36, S, 3) uint8 RGB above a caption, S ≈ `PANEL_SIDE_PX`.
    """
    valid = bev.valid[0, 0].detach().cpu().numpy().astype(bool)
    image = features_to_rgb(bev.G[0], basis)
    image[~valid] = _INVALID_GREY
    image = _upscale(image)
    _draw_robot_marker(image)
    return _with_caption(image, "PCA colours shared with the aerial features F", lines=2)


# ------------------------------------------------------------------------------------------ PCA


@dataclass(frozen=True)
class FeatureBasis:
    """A 3-component PCA projection of unit-normalised D-dimensional features to RGB.

    Attributes:
        mean: (D,) float32 mean of the fitted (unit) features.
        components: (3, D) float32 principal directions (rows), signs fixed so that each row's
            largest-magnitude entry is positive (the same features always give the same colours).
        low, high: (3,) float32 2nd / 98th percentiles of the fitted projections (the colour stretch).
    """

    mean: np.ndarray
    components: np.ndarray
    low: np.ndarray
    high: np.ndarray


def _unit_rows(features: Tensor) -> np.ndarray:
    """(D, H, W) tensor → (H·W, D) float32 numpy rows, each L2-normalised (zeros stay zero)."""
    d = features.shape[0]
    x = features.detach().float().reshape(d, -1).T.cpu().numpy()
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.maximum(norm, 1e-6)


def feature_basis(features: Tensor, valid: Tensor | None = None, *, max_samples: int = 4096) -> FeatureBasis:
    """Fit the RGB PCA basis on a feature map.

    Args:
        features: (1, D, H, W) or (D, H, W) features (G or F).
        valid: (1, 1, H, W) / (H, W) bool cells to fit on, or None for all.
        max_samples: fit on at most this many cells (an even stride over them; deterministic).

    Returns:
        The `FeatureBasis` (D < 3 pads the missing components with zeros).
    """
    f = features[0] if features.ndim == 4 else features
    rows = _unit_rows(f)
    if valid is not None:
        mask = valid.detach().reshape(-1).cpu().numpy().astype(bool)
        rows = rows[mask] if mask.any() else rows
    step = max(1, math.ceil(rows.shape[0] / max_samples))
    rows = rows[::step]
    mean = rows.mean(axis=0)
    # The principal directions as eigenvectors of the D × D scatter matrix: the same as the SVD of the
    # (M, D) rows, in microseconds instead of the 0.2–0.5 s OpenBLAS's threaded SVD of a 4096 × 16
    # matrix takes on a busy two-core machine (time the filter would lose).
    centred = (rows - mean).astype(np.float64)
    _, vectors = np.linalg.eigh(centred.T @ centred)  # eigenvalues ascending
    components = np.zeros((3, rows.shape[1]), dtype=np.float32)
    k = min(3, vectors.shape[1])
    components[:k] = vectors[:, ::-1][:, :k].T
    flip = np.sign(components[np.arange(3), np.abs(components).argmax(axis=1)])
    components *= np.where(flip == 0, 1.0, flip)[:, None]
    projected = (rows - mean) @ components.T
    low, high = np.percentile(projected, 2, axis=0), np.percentile(projected, 98, axis=0)
    return FeatureBasis(mean.astype(np.float32), components, low.astype(np.float32), high.astype(np.float32))


def features_to_rgb(features: Tensor, basis: FeatureBasis) -> np.ndarray:
    """(D, H, W) features → (H, W, 3) uint8 RGB through a `FeatureBasis` (unit-normalised first)."""
    _, height, width = features.shape
    projected = (_unit_rows(features) - basis.mean) @ basis.components.T  # (H·W, 3)
    scaled = (projected - basis.low) / np.maximum(basis.high - basis.low, 1e-6)
    return (np.clip(scaled, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8).reshape(height, width, 3)


# ------------------------------------------------------------------------------------------ aerial


def weight_ramp(t: np.ndarray) -> np.ndarray:
    """The particle-weight colour ramp: t ∈ [0, 1] (..,) → (.., 3) uint8 RGB, the bright middle of turbo
    (blue → green → yellow → orange), which stays visible on aerial imagery at both ends."""
    t = np.asarray(t, dtype=np.float64)
    return _colormap((0.15 + 0.7 * np.clip(t, 0.0, 1.0)).reshape(1, -1), cv2.COLORMAP_TURBO)[0].reshape(*t.shape, 3)


def weight_colors(log_weights: np.ndarray) -> np.ndarray:
    """Colours of particles by weight: `weight_ramp` over log10(w / w_max) from −3 (blue) to 0 (orange).

    Args:
        log_weights: (N,) log-weights (any normalisation; −inf allowed).

    Returns:
        (N, 3) uint8 RGB.
    """
    log_w = np.asarray(log_weights, dtype=np.float64)
    finite = np.isfinite(log_w)
    top = log_w[finite].max() if finite.any() else 0.0
    t = np.where(finite, np.clip(1.0 + (log_w - top) / (3.0 * math.log(10.0)), 0.0, 1.0), 0.0)
    return weight_ramp(t)


def aerial_features_panel(
    aerial: AerialFeatures,
    basis: FeatureBasis,
    particles_local: np.ndarray | None,
    log_weights: np.ndarray | None,
    estimate_local: np.ndarray | None,
    gt_local: np.ndarray | None,
) -> np.ndarray:
    """F of the crop through the PCA basis, north-up, with particles, estimate and ground truth.

    Args:
        aerial: the crop's features (F (1, D, h, w), `T_local_feat`, the crop and its valid mask).
        basis: the PCA basis (`feature_basis`).
        particles_local: (N, 3) map-local particle poses, or None.
        log_weights: (N,) their log-weights (colours, `weight_colors`), or None.
        estimate_local, gt_local: (3,) map-local poses to mark, or None.

    Returns:
        (S + 36, S, 3) uint8 RGB above the weight legend, S ≈ `PANEL_SIDE_PX`; area beyond the map's
        edge darkened.
    """
    image = features_to_rgb(aerial.F[0], basis)
    h_feat = image.shape[0]
    valid = cv2.resize(aerial.crop.valid.astype(np.uint8), (image.shape[1], h_feat), interpolation=cv2.INTER_NEAREST)
    image[valid == 0] = (image[valid == 0] * 0.25).astype(np.uint8)
    image = _upscale(image)
    if image.shape[1] != PANEL_SIDE_PX:  # a wide window (after a global search) is fitted to the panel
        image = _fit_width(image, cv2.INTER_AREA if image.shape[1] > PANEL_SIDE_PX else cv2.INTER_NEAREST)
    to_px = _local_to_panel(aerial, image.shape[0] / h_feat)
    if particles_local is not None and len(particles_local):
        colors = weight_colors(log_weights) if log_weights is not None else np.full((len(particles_local), 3), 255, np.uint8)
        order = np.argsort(log_weights) if log_weights is not None else np.arange(len(particles_local))
        pixels = to_px(particles_local[:, :2])
        for i in order:  # heaviest drawn last, on top
            cv2.circle(image, _pt(pixels[i]), 2, tuple(int(c) for c in colors[i]), -1, cv2.LINE_AA)
    _draw_pose_marks(image, to_px, estimate_local, gt_local)
    return _with_colorbar(
        image, weight_ramp, "1e-3", "1 x max  particle weight", caption="white: estimate, green: ground truth"
    )


def _local_to_panel(aerial: AerialFeatures, scale: float):
    """A function mapping (..., 2) map-local metres to panel pixel coordinates (x right, y down)."""
    T_feat_local = np.linalg.inv(aerial.T_local_feat.detach().cpu().double().numpy())

    def to_px(xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        cr = xy @ T_feat_local[:2, :2].T + T_feat_local[:2, 2]  # continuous feature pixel (col, row)
        return cr * scale

    return to_px


# ------------------------------------------------------------------------------------------ likelihood


@dataclass(frozen=True)
class LikelihoodGrid:
    """Scores of a square grid of positions over a crop at one heading.

    Attributes:
        scores: (side, side) float32 scores s ∈ [−1, 1], row 0 north, column 0 west.
        xy_local: (side, side, 2) float64 map-local positions scored (cell centres of the grid).
        yaw_rad: the heading every position was scored at.
        spacing_m: the grid's spacing.
    """

    scores: np.ndarray
    xy_local: np.ndarray
    yaw_rad: float
    spacing_m: float


def likelihood_grid_side(valid_cells: int, feature_dim: int, *, budget: int = LIKELIHOOD_WORK_BUDGET) -> int:
    """Side of the likelihood grid that keeps poses × cells × channels within `budget` (clamped to 4…32)."""
    per_pose = max(int(valid_cells), 1) * max(int(feature_dim), 1)
    return int(min(32, max(4, math.isqrt(max(budget // per_pose, 1)))))


def likelihood_grid(
    net: Any, bev: BevOutput, aerial: AerialFeatures, yaw_rad: float, *, side: int | None = None
) -> LikelihoodGrid:
    """Score a grid of positions over the whole crop at one heading, as the filter scores particles.

    Args:
        net: the `BevPatchNet` (its `score` is the filter's observation model).
        bev: the frame's BEV (B = 1).
        aerial: the crop's features.
        yaw_rad: the heading (map-local = UTM) to score every position at.
        side: grid side; default `likelihood_grid_side` of the BEV's valid cells (a bounded cost).

    Returns:
        The `LikelihoodGrid`.
    """
    if side is None:
        side = likelihood_grid_side(int(bev.valid.sum()), bev.G.shape[1])
    crop = aerial.crop
    size_m = crop.size_px * crop.res_m_per_px
    offsets = (np.arange(side) + 0.5) / side  # cell centres in [0, 1]
    cols, rows = np.meshgrid(offsets * crop.size_px, offsets * crop.size_px)  # crop pixels, row 0 north
    xy = crop.crop_to_local(np.stack([cols, rows], axis=-1))  # (side, side, 2)
    poses = np.concatenate([xy.reshape(-1, 2), np.full((side * side, 1), float(yaw_rad))], axis=1)
    device = aerial.F.device
    with torch.inference_mode():
        scores = net.score(bev, aerial.F, torch.as_tensor(poses, dtype=torch.float32, device=device), aerial.T_local_feat)
    return LikelihoodGrid(
        scores=scores.float().cpu().numpy().reshape(side, side),
        xy_local=xy,
        yaw_rad=float(yaw_rad),
        spacing_m=size_m / side,
    )


def likelihood_panel(
    grid: LikelihoodGrid,
    aerial: AerialFeatures,
    estimate_local: np.ndarray | None,
    gt_local: np.ndarray | None,
    *,
    tau_s: float,
    alpha: float = 1.0,
) -> np.ndarray:
    """The relative likelihood exp(α·(s − s_max)/τ_s) over the crop (inferno), north-up, with marks.

    One flat cell per grid position (nearest-neighbour): honest about the grid's resolution, and ~10×
    smaller as PNG than a smooth upsampling.

    Args:
        grid: the scored grid (`likelihood_grid`).
        aerial: the crop it was scored on (for the pixel mapping).
        estimate_local, gt_local: (3,) map-local poses to mark, or None.
        tau_s: the filter's temperature τ_s.
        alpha: the attenuation α the filter applied this frame.

    Returns:
        (PANEL_SIDE_PX + 36, PANEL_SIDE_PX, 3) uint8 RGB above its legend.
    """
    scores = grid.scores.astype(np.float64)
    relative = np.exp(alpha * (scores - scores.max()) / max(tau_s, 1e-9))
    side = PANEL_SIDE_PX
    image = _colormap(cv2.resize(relative.astype(np.float32), (side, side), interpolation=cv2.INTER_NEAREST), cv2.COLORMAP_INFERNO)
    crop_px = aerial.crop.size_px
    crop_to_panel = side / crop_px
    T_crop_local = aerial.crop.T_crop_local

    def to_px(xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        return (xy @ T_crop_local[:2, :2].T + T_crop_local[:2, 2]) * crop_to_panel

    _draw_pose_marks(image, to_px, estimate_local, gt_local)
    caption = f"score s {scores.min():+.2f} .. {scores.max():+.2f} on a {grid.spacing_m:.1f} m grid"
    return _with_colorbar(image, cv2.COLORMAP_INFERNO, "0", "1  p / p_max", caption=caption)


# ------------------------------------------------------------------------------------------ drawing


def _colormap(values: np.ndarray, colormap: int) -> np.ndarray:
    """Values in [0, 1] of shape (H, W) → (H, W, 3) uint8 RGB through an OpenCV colormap."""
    v = np.nan_to_num(np.asarray(values, dtype=np.float32), nan=0.0)
    index = (np.clip(v, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return np.ascontiguousarray(cv2.applyColorMap(index, colormap)[..., ::-1])


def _fit_width(image: np.ndarray, interpolation: int) -> np.ndarray:
    height, width = image.shape[:2]
    new_h = max(1, round(height * PANEL_SIDE_PX / width))
    return np.ascontiguousarray(cv2.resize(image, (PANEL_SIDE_PX, new_h), interpolation=interpolation))


def _upscale(image: np.ndarray) -> np.ndarray:
    """Nearest-neighbour upscale by the integer factor that brings the side closest to `PANEL_SIDE_PX`."""
    factor = max(1, round(PANEL_SIDE_PX / image.shape[1]))
    if factor == 1:
        return np.ascontiguousarray(image)
    return np.ascontiguousarray(np.repeat(np.repeat(image, factor, axis=0), factor, axis=1))


def _with_colorbar(
    image: np.ndarray, colormap, low: str, high: str, *, reverse: bool = False, caption: str | None = None
) -> np.ndarray:
    """Append a legend: the colour ramp (an OpenCV colormap id, or a function of t ∈ [0, 1] → RGB), the
    labels of its two ends and an optional caption line."""
    width = image.shape[1]
    ramp = np.linspace(1.0, 0.0, width) if reverse else np.linspace(0.0, 1.0, width)
    bar = np.full((22 if caption is None else 36, width, 3), _BACKGROUND, dtype=np.uint8)
    bar[2:8] = colormap(ramp) if callable(colormap) else _colormap(ramp[None, :], colormap)
    cv2.putText(bar, low, (2, 19), _FONT, 0.36, _TEXT, 1, cv2.LINE_AA)
    (w, _), _ = cv2.getTextSize(high, _FONT, 0.36, 1)
    cv2.putText(bar, high, (width - w - 2, 19), _FONT, 0.36, _TEXT, 1, cv2.LINE_AA)
    if caption is not None:
        cv2.putText(bar, caption, (2, 32), _FONT, 0.36, (150, 156, 164), 1, cv2.LINE_AA)
    return np.concatenate([image, bar], axis=0)


def _with_caption(image: np.ndarray, text: str, *, lines: int = 1) -> np.ndarray:
    """Append a strip of muted text (as tall as a colour bar with `lines` = 2 plus its caption)."""
    strip = np.full((22 if lines == 1 else 36, image.shape[1], 3), _BACKGROUND, dtype=np.uint8)
    cv2.putText(strip, text, (2, 15), _FONT, 0.36, (150, 156, 164), 1, cv2.LINE_AA)
    return np.concatenate([image, strip], axis=0)


def _pt(xy: np.ndarray) -> tuple[int, int]:
    return int(round(float(xy[0]))), int(round(float(xy[1])))


def _draw_robot_marker(image: np.ndarray) -> None:
    """A small white triangle at the BEV's robot cell (bottom-centre), pointing up (forward)."""
    h, w = image.shape[:2]
    cx, base = w // 2, h - 2
    tri = np.array([[cx, base - 10], [cx - 6, base], [cx + 6, base]], dtype=np.int32)
    cv2.fillPoly(image, [tri], (255, 255, 255), cv2.LINE_AA)
    cv2.polylines(image, [tri], True, (0, 0, 0), 1, cv2.LINE_AA)


def _draw_arrow(image: np.ndarray, xy_px: np.ndarray, yaw_rad: float, color, length_px: float = 16.0) -> None:
    """An arrow from a pixel along a map heading (counter-clockwise from east; pixel y points south)."""
    tip = xy_px + length_px * np.array([math.cos(yaw_rad), -math.sin(yaw_rad)])
    cv2.arrowedLine(image, _pt(xy_px), _pt(tip), (0, 0, 0), 4, cv2.LINE_AA, tipLength=0.35)
    cv2.arrowedLine(image, _pt(xy_px), _pt(tip), color, 2, cv2.LINE_AA, tipLength=0.35)


def _draw_pose_marks(image: np.ndarray, to_px, estimate_local: np.ndarray | None, gt_local: np.ndarray | None) -> None:
    """Ground truth as a green ring with its heading, the estimate as a white arrow (drawn on top)."""
    if gt_local is not None:
        p = to_px(np.asarray(gt_local[:2]))
        cv2.circle(image, _pt(p), 6, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.circle(image, _pt(p), 6, _GT_COLOR, 2, cv2.LINE_AA)
        _draw_arrow(image, p, float(gt_local[2]), _GT_COLOR, 12.0)
    if estimate_local is not None:
        p = to_px(np.asarray(estimate_local[:2]))
        cv2.circle(image, _pt(p), 3, _ESTIMATE_COLOR, -1, cv2.LINE_AA)
        _draw_arrow(image, p, float(estimate_local[2]), _ESTIMATE_COLOR)
