"""The geometry of the map view: cameras as viser reports them, the ground plane, and the line segments of its overlays.

Everything is in the map-local frame (UTM − `GeoMap.origin_utm`; x east, y north, z up, metres); the
ground is the plane z = 0.

Convention:
    Cameras as viser reports them: `wxyz` rotates OpenCV camera coordinates (x right, y down, z forward)
    into the world, `fov` is vertical (radians), screen positions are (u, v) in [0, 1] from the
    top-left corner. "Top-down" views look straight down with north up on the screen, the camera a hair
    south of the vertical through its target (a camera exactly above it has no defined "up").
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "Z_CROP",
    "Z_GPS",
    "Z_GT",
    "Z_PARTICLES",
    "Z_POSES",
    "Z_SCALE_BAR",
    "Z_TOOL",
    "Z_TRACKS",
    "arrow_segments",
    "chunk_slices",
    "ground_to_screen",
    "meters_per_pixel",
    "nice_length_m",
    "polyline_segments",
    "ray_to_ground",
    "ring_segments",
    "screen_to_ground",
    "square_segments",
    "top_down_camera",
]

# Heights above the ground (m) that order the overlays above the orthophoto and each other. They are
# centimetres so that perspective does not shift them visibly off their ground position (an overlay at
# height z seen from height h appears displaced by z / h of its distance from the view's centre); the
# cameras' near plane follows the viewing distance (`app.console.scene_views.NEAR_FRACTION`) to keep the
# depth buffer fine enough to separate them at any zoom.
Z_CROP, Z_GPS, Z_TRACKS, Z_GT, Z_PARTICLES, Z_POSES, Z_TOOL, Z_SCALE_BAR = (
    0.010, 0.015, 0.020, 0.025, 0.030, 0.035, 0.040, 0.045
)
_TOP_VIEW_SOUTH_OFFSET = 1e-4  # fraction of the height the camera sits south of its target

# ------------------------------------------------------------------------------------------ camera math


def _camera_rotation(wxyz: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) → (3, 3) rotation `R_world_camera`."""
    w, x, y, z = (float(v) for v in np.asarray(wxyz, dtype=np.float64) / np.linalg.norm(wxyz))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def ray_to_ground(origin: np.ndarray, through: np.ndarray) -> np.ndarray | None:
    """Where the ray from `origin` through `through` meets the ground plane z = 0.

    Args:
        origin: (3,) ray origin (the camera), world metres.
        through: (3,) a second point on the ray.

    Returns:
        (2,) float64 ground point (x, y), or None when the ray is parallel to the ground or points up.
    """
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(through, dtype=np.float64) - o
    if abs(d[2]) < 1e-12:
        return None
    t = -o[2] / d[2]
    if t <= 0:
        return None
    return (o + t * d)[:2]


def screen_to_ground(
    position: np.ndarray, wxyz: np.ndarray, fov_rad: float, aspect: float, screen_uv: np.ndarray
) -> np.ndarray | None:
    """The ground point (z = 0) under a screen position of a pinhole camera.

    Args:
        position: (3,) camera position, world metres.
        wxyz: (4,) camera orientation `R_world_camera` (OpenCV axes, see the module Convention).
        fov_rad: vertical field of view.
        aspect: width / height of the view.
        screen_uv: (2,) screen position, (0, 0) top-left, (1, 1) bottom-right.

    Returns:
        (2,) float64 (x, y), or None when that pixel sees no ground.
    """
    u, v = (float(s) for s in screen_uv)
    tan_half = math.tan(fov_rad / 2.0)
    ray_camera = np.array([(2.0 * u - 1.0) * tan_half * aspect, (2.0 * v - 1.0) * tan_half, 1.0])
    p = np.asarray(position, dtype=np.float64)
    return ray_to_ground(p, p + _camera_rotation(wxyz) @ ray_camera)


def ground_to_screen(
    position: np.ndarray, wxyz: np.ndarray, fov_rad: float, aspect: float, xy: np.ndarray
) -> np.ndarray | None:
    """The screen position (u, v) of a ground point (x, y, 0); the inverse of `screen_to_ground`.

    Returns:
        (2,) float64 (u, v), or None when the point is behind the camera.
    """
    R = _camera_rotation(wxyz)
    point = np.array([float(xy[0]), float(xy[1]), 0.0]) - np.asarray(position, dtype=np.float64)
    c = R.T @ point
    if c[2] <= 0:
        return None
    tan_half = math.tan(fov_rad / 2.0)
    return np.array([(c[0] / c[2] / (tan_half * aspect) + 1.0) / 2.0, (c[1] / c[2] / tan_half + 1.0) / 2.0])


def meters_per_pixel(distance_m: float, fov_rad: float, image_height_px: int) -> float:
    """Ground metres per screen pixel at a viewing distance (exact for a plane facing the camera)."""
    return 2.0 * distance_m * math.tan(fov_rad / 2.0) / max(int(image_height_px), 1)


def top_down_camera(center_xy: np.ndarray, height_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Position and look-at of a top-down, north-up camera `height_m` above a ground point.

    Returns:
        (position (3,), look_at (3,)), float64.
    """
    x, y = float(center_xy[0]), float(center_xy[1])
    south = max(_TOP_VIEW_SOUTH_OFFSET * height_m, 1e-3)
    return np.array([x, y - south, height_m]), np.array([x, y, 0.0])


def nice_length_m(max_m: float) -> float:
    """The largest 1, 2 or 5 × 10^k metres not above `max_m` (scale-bar lengths)."""
    if not (max_m > 0 and math.isfinite(max_m)):
        return 1.0
    exponent = math.floor(math.log10(max_m))
    for mantissa in (5.0, 2.0, 1.0):
        if mantissa * 10**exponent <= max_m:
            return mantissa * 10**exponent
    return 10 ** (exponent - 1) * 5.0


# ------------------------------------------------------------------------------------------ geometry helpers


def polyline_segments(xy: np.ndarray, z: float) -> np.ndarray:
    """(M, 2) points (NaN rows break the line) → (K, 2, 3) float32 segments between consecutive finite points."""
    xy = np.asarray(xy, dtype=np.float64)
    finite = np.isfinite(xy).all(axis=1)
    pair = finite[:-1] & finite[1:]
    a, b = xy[:-1][pair], xy[1:][pair]
    out = np.empty((len(a), 2, 3), dtype=np.float32)
    out[:, 0, :2], out[:, 1, :2] = a, b
    out[:, :, 2] = z
    return out


def chunk_slices(num_points: int, chunk: int, *, overlap: int = 1) -> list[slice]:
    """The chunks a track of `num_points` points is drawn in: point ranges of `chunk` steps each.

    Chunk i covers points ``[i·chunk, (i+1)·chunk + overlap)`` (clipped to the track), so with
    ``overlap=1`` consecutive chunks share their end point and the line has no gaps; a track that
    grows changes only its last chunk (or adds one).

    Args:
        num_points: points in the track (M ≥ 0).
        chunk: steps per chunk (≥ 1).
        overlap: points a chunk repeats from the next (1 for lines, 0 for point sets).

    Returns:
        The slices, in order.
    """
    if chunk < 1 or overlap < 0:
        raise ValueError(f"chunk must be ≥ 1 and overlap ≥ 0, got {chunk}, {overlap}")
    count = math.ceil((num_points - overlap) / chunk) if num_points > overlap else 0
    return [slice(i * chunk, min((i + 1) * chunk + overlap, num_points)) for i in range(count)]


def arrow_segments(xy: np.ndarray, yaw_rad: float, length_m: float, z: float) -> np.ndarray:
    """(3, 2, 3) segments of an arrow (shaft and two head strokes) from `xy` along `yaw_rad`."""
    start = np.asarray(xy, dtype=np.float64)[:2]
    direction = np.array([math.cos(yaw_rad), math.sin(yaw_rad)])
    tip = start + length_m * direction
    segments = [(start, tip)]
    for side in (+1.0, -1.0):
        angle = yaw_rad + math.pi + side * math.radians(28.0)
        segments.append((tip, tip + 0.35 * length_m * np.array([math.cos(angle), math.sin(angle)])))
    out = np.array([[[*a, z], [*b, z]] for a, b in segments], dtype=np.float32)
    return out


def ring_segments(center: np.ndarray, cov_xy: np.ndarray, scale: float, z: float, n: int = 64) -> np.ndarray:
    """(n, 2, 3) segments of the `scale`-σ ellipse of a 2×2 covariance around `center`."""
    cov = np.asarray(cov_xy, dtype=np.float64)
    cov = 0.5 * (cov + cov.T)
    values, vectors = np.linalg.eigh(cov)
    radii = scale * np.sqrt(np.clip(values, 0.0, None))
    t = np.linspace(0.0, 2.0 * math.pi, n + 1)
    circle = np.stack([np.cos(t), np.sin(t)], axis=1) * radii
    points = circle @ vectors.T + np.asarray(center, dtype=np.float64)[:2]
    return polyline_segments(points, z)


def square_segments(corners_xy: np.ndarray, z: float) -> np.ndarray:
    """(4, 2, 3) segments of a closed quadrilateral given its 4 corners in order."""
    closed = np.concatenate([corners_xy, corners_xy[:1]], axis=0)
    return polyline_segments(closed, z)
