"""The overlay layers of the map view: what a snapshot draws, and each browser's scene nodes for it.

`snapshot_geometry` turns a `SessionSnapshot` into `OverlayGeometry` (map-local metres, computed once per
snapshot for every browser); `OverlayNodes` are one browser's client-scoped nodes (viser's
`ClientHandle.scene`): the particles as ONE point cloud coloured by weight (`panels.weight_colors`)
and heading ticks for the heaviest ones (one line-segments node); the estimate with its heading and its
2σ position-covariance ellipse; the ground-truth pose; the tracks of the estimate, the ground truth,
dead reckoning and the GPS fixes, in chunks of `chunk_slices` of which only those that changed go out
again; the outline of the aerial crop. Hidden layers are not sent at all; unchanged properties are
never re-sent (viser compares them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import viser

from app.console.panels import weight_colors, weight_ramp
from app.console.scene_geometry import (
    Z_CROP,
    Z_GPS,
    Z_GT,
    Z_PARTICLES,
    Z_POSES,
    Z_TRACKS,
    arrow_segments,
    chunk_slices,
    polyline_segments,
    ring_segments,
    square_segments,
)

if TYPE_CHECKING:
    from app.console.session import SessionSnapshot

__all__ = ["COLORS", "ESTIMATE_ARROW_COLOR", "LAYERS", "OverlayGeometry", "OverlayNodes", "legend_html",
           "snapshot_geometry"]

# Colours (RGB) of the layers; the legend in the map panel lists them.
COLORS: dict[str, tuple[int, int, int]] = {
    "estimate": (255, 79, 216),
    "ground_truth": (60, 220, 90),
    "dead_reckoning": (255, 159, 28),
    "whatif": (45, 212, 191),
    "gps": (255, 225, 77),
    "crop": (56, 189, 248),
    "tool": (196, 181, 253),
    "click": (56, 189, 248),
}
LAYERS: dict[str, str] = {
    "particles": "Particles",
    "headings": "Particle headings",
    "estimate": "Estimate + 2σ",
    "ground_truth": "Ground truth",
    "dead_reckoning": "Dead reckoning",
    "gps": "GPS fixes",
    "estimate_track": "Estimate track",
    "whatif": "What-if track",
    "crop": "Aerial crop",
}
"""The layer switches of a browser's view (key → label); all on by default."""
_TRACK_LAYER = {"estimate": "estimate_track", "ground_truth": "ground_truth", "dead_reckoning": "dead_reckoning",
                "whatif": "whatif"}
ESTIMATE_ARROW_COLOR = (255, 255, 255)

@dataclass(frozen=True)
class OverlayGeometry:
    """What a snapshot draws, in map-local metres, computed once per snapshot for every browser.

    Attributes:
        version, frame_index: the snapshot's.
        particles: (N, 3) float32 ground points, or None; colors: (N, 3) uint8.
        top_xy, top_yaw, top_colors: the heaviest particles (heaviest last): (K, 2), (K,), (K, 3).
        estimate: (x, y, θ) or None; cov_xy: (2, 2) or None (not finite). gt: (x, y, θ) or None.
        tracks: track key → (M, 2) float64 points (NaN where unknown), or None before initialisation.
        gps: (M, 2) float64 fixes (NaN rows: none that frame), or None.
        crop: (4, 2) corners of the aerial crop, or None.
    """

    version: int | None
    frame_index: int | None
    particles: np.ndarray | None
    colors: np.ndarray | None
    top_xy: np.ndarray | None
    top_yaw: np.ndarray | None
    top_colors: np.ndarray | None
    estimate: np.ndarray | None
    cov_xy: np.ndarray | None
    gt: np.ndarray | None
    tracks: dict[str, np.ndarray | None]
    gps: np.ndarray | None
    crop: np.ndarray | None


def snapshot_geometry(snapshot: SessionSnapshot | None, origin_utm: np.ndarray, top_particles: int) -> OverlayGeometry:
    """What a snapshot draws (None: nothing yet).

    Args:
        snapshot: the session's snapshot, or None.
        origin_utm: (2,) the map's `GeoMap.origin_utm`.
        top_particles: particles that get a heading tick (the heaviest).

    Returns:
        Its `OverlayGeometry`.
    """
    result = None if snapshot is None else snapshot.result
    particles = colors = top_xy = top_yaw = top_colors = None
    if result is not None and result.particles is not None:
        poses = result.particles.poses.detach().cpu().double().numpy()  # (N, 3) map-local
        log_w = result.particles.log_weights.detach().cpu().double().numpy()
        particles = np.concatenate([poses[:, :2], np.full((len(poses), 1), Z_PARTICLES)], axis=1).astype(np.float32)
        colors = weight_colors(log_w)
        top = np.argsort(log_w)[-top_particles:]
        top_xy, top_yaw, top_colors = poses[top, :2], poses[top, 2], colors[top]
    estimate = cov_xy = None
    if result is not None:
        pose = np.asarray(result.pose_utm, dtype=np.float64)
        estimate = np.array([*(pose[:2] - origin_utm), pose[2]])
        cov = np.asarray(result.covariance, dtype=np.float64)[:2, :2]
        cov_xy = cov if np.isfinite(cov).all() else None
    frame = None if snapshot is None else snapshot.frame
    gt_utm = result.gt_pose_utm if result is not None else getattr(frame, "gt_pose_utm", None)
    gt = None
    if gt_utm is not None:
        g = np.asarray(gt_utm, dtype=np.float64)
        gt = np.array([*(g[:2] - origin_utm), g[2]])
    history = None if snapshot is None else snapshot.history
    tracks: dict[str, np.ndarray | None] = dict.fromkeys(_TRACK_LAYER)
    gps = None
    if history is not None and len(history.t):
        tracks |= {
            "estimate": np.asarray(history.est_utm)[:, :2] - origin_utm,
            "ground_truth": np.asarray(history.gt_utm)[:, :2] - origin_utm,
            "dead_reckoning": np.asarray(history.odom_utm)[:, :2] - origin_utm,
        }
        gps = np.asarray(history.gps_utm)[:, :2] - origin_utm
    whatif = None if snapshot is None else snapshot.whatif
    if whatif is not None:
        tracks["whatif"] = np.asarray(whatif.est_utm)[:, :2] - origin_utm
    crop = None
    aerial = None if snapshot is None else snapshot.aerial
    if aerial is not None:
        s = float(aerial.crop.size_px)
        crop = aerial.crop.crop_to_local(np.array([[0.0, 0.0], [s, 0.0], [s, s], [0.0, s]]))
    return OverlayGeometry(
        version=None if snapshot is None else snapshot.version,
        frame_index=None if snapshot is None else snapshot.frame_index,
        particles=particles, colors=colors, top_xy=top_xy, top_yaw=top_yaw, top_colors=top_colors,
        estimate=estimate, cov_xy=cov_xy, gt=gt, tracks=tracks, gps=gps, crop=crop,
    )


class OverlayNodes:
    """One browser's overlay nodes (client-scoped, hidden until the first update) and what it was sent.

    Used by the scene's render thread only.

    Args:
        scene: the browser's `ClientHandle.scene`.
        track_chunk_frames: frames per track chunk (see `chunk_slices`).

    Attributes:
        nodes: the scene nodes by role (particles, headings, estimate, ellipse, gt, crop, and the track
            groups track_<key>, gps).
        chunks: track key (and "gps") → the chunk nodes drawn so far, in order.
    """

    def __init__(self, scene: viser.SceneApi, *, track_chunk_frames: int) -> None:
        if track_chunk_frames < 1:
            raise ValueError(f"track_chunk_frames must be ≥ 1, got {track_chunk_frames}")
        self.scene = scene
        self.track_chunk_frames = int(track_chunk_frames)
        self.nodes: dict[str, Any] = {}
        self.chunks: dict[str, list[Any]] = {key: [] for key in (*_TRACK_LAYER, "gps")}
        empty_segments = np.zeros((1, 2, 3), dtype=np.float32)
        empty_points = np.zeros((1, 3), dtype=np.float32)

        def lines(name: str, color: tuple[int, int, int], thickness: float) -> viser.LineSegmentsHandle:
            return scene.add_line_segments(
                name, empty_segments, color, thickness=thickness, thickness_units="screen", visible=False
            )

        nodes = self.nodes
        nodes["crop"] = lines("/overlay/crop", COLORS["crop"], 1.5)
        for key in ("dead_reckoning", "ground_truth", "whatif", "estimate"):  # drawn in this order (estimate on top)
            nodes[f"track_{key}"] = scene.add_frame(f"/overlay/tracks/{key}", show_axes=False, visible=False)
        nodes["gps"] = scene.add_frame("/overlay/tracks/gps", show_axes=False, visible=False)
        nodes["particles"] = scene.add_point_cloud(
            "/overlay/particles", empty_points, (255, 255, 255), point_size=0.4, point_shape="circle",
            precision="float32", point_shading="flat", visible=False,
        )
        nodes["headings"] = lines("/overlay/particle_headings", (255, 255, 255), 1.2)
        nodes["gt"] = lines("/overlay/gt_pose", COLORS["ground_truth"], 3.0)
        nodes["ellipse"] = lines("/overlay/estimate_2sigma", ESTIMATE_ARROW_COLOR, 2.0)
        nodes["estimate"] = lines("/overlay/estimate_pose", ESTIMATE_ARROW_COLOR, 3.5)

    def draw(self, g: OverlayGeometry, layers: dict[str, bool], m_px: float) -> None:
        """Update the nodes to a snapshot's geometry (call inside the client's `atomic()` block).

        Args:
            g: what to draw.
            layers: layer key (`LAYERS`) → shown; hidden layers are not sent.
            m_px: ground metres per screen pixel of the browser's view (marker sizes follow it).
        """
        self._draw_particles(g, layers, m_px)
        self._draw_poses(g, layers, m_px)
        self._draw_tracks(g, layers, m_px)
        self._draw_crop(g, layers)

    def _draw_particles(self, g: OverlayGeometry, on: dict[str, bool], m_px: float) -> None:
        cloud, ticks = self.nodes["particles"], self.nodes["headings"]
        shown = on["particles"] and g.particles is not None
        if shown:
            cloud.points = g.particles
            cloud.colors = g.colors
            cloud.point_size = max(0.25, 4.0 * m_px)
        cloud.visible = shown
        shown = shown and on["headings"]
        if shown:
            length = max(1.0, 14.0 * m_px)
            ends = g.top_xy + length * np.stack([np.cos(g.top_yaw), np.sin(g.top_yaw)], axis=1)
            segments = np.zeros((len(g.top_xy), 2, 3), dtype=np.float32)
            segments[:, 0, :2], segments[:, 1, :2], segments[:, :, 2] = g.top_xy, ends, Z_PARTICLES
            ticks.points = segments
            ticks.colors = np.repeat(g.top_colors[:, None, :], 2, axis=1)
        ticks.visible = shown

    def _draw_poses(self, g: OverlayGeometry, on: dict[str, bool], m_px: float) -> None:
        """The estimate (arrow, 2σ ellipse) and the ground truth of the frame shown (also before initialisation)."""
        estimate, ellipse, gt = self.nodes["estimate"], self.nodes["ellipse"], self.nodes["gt"]
        shown = on["estimate"] and g.estimate is not None
        if shown:
            estimate.points = arrow_segments(g.estimate[:2], float(g.estimate[2]), max(3.0, 36.0 * m_px), Z_POSES)
        estimate.visible = shown
        shown = shown and g.cov_xy is not None
        if shown:
            ellipse.points = ring_segments(g.estimate[:2], g.cov_xy, 2.0, Z_POSES)
        ellipse.visible = shown
        shown = on["ground_truth"] and g.gt is not None
        if shown:
            size = max(2.0, 22.0 * m_px)
            ring = ring_segments(g.gt[:2], np.eye(2) * (0.3 * size) ** 2, 1.0, Z_GT, n=24)
            gt.points = np.concatenate([ring, arrow_segments(g.gt[:2], float(g.gt[2]), size, Z_GT)])
        gt.visible = shown

    def _draw_tracks(self, g: OverlayGeometry, on: dict[str, bool], m_px: float) -> None:
        """The tracks in chunks: only chunks whose points changed go out (viser skips equal arrays)."""
        scene = self.scene
        k = self.track_chunk_frames
        for key, layer in _TRACK_LAYER.items():
            group, chunks, xy = self.nodes[f"track_{key}"], self.chunks[key], g.tracks[key]
            shown = on[layer] and xy is not None
            group.visible = shown
            if not shown:
                continue  # not sent while hidden: the next update with the layer on catches up
            slices = chunk_slices(len(xy), k, overlap=1)
            for i, part in enumerate(slices):
                segments = polyline_segments(xy[part], Z_TRACKS)
                if i == len(chunks):
                    placeholder = segments if len(segments) else np.zeros((1, 2, 3), np.float32)
                    chunks.append(scene.add_line_segments(
                        f"/overlay/tracks/{key}/c{i:05d}", placeholder, COLORS[key], thickness=2.0,
                        thickness_units="screen", visible=bool(len(segments))))
                    continue
                if len(segments):
                    chunks[i].points = segments
                chunks[i].visible = bool(len(segments))
            for handle in chunks[len(slices):]:
                handle.remove()
            del chunks[len(slices):]
        group, chunks, gps = self.nodes["gps"], self.chunks["gps"], g.gps
        shown = on["gps"] and gps is not None
        group.visible = shown
        if not shown:
            return
        size = max(0.25, 2.5 * m_px)
        slices = chunk_slices(len(gps), k, overlap=0)
        for i, part in enumerate(slices):
            fixes = gps[part][np.isfinite(gps[part]).all(axis=1)]
            points = np.concatenate([fixes, np.full((len(fixes), 1), Z_GPS)], axis=1).astype(np.float32)
            if i == len(chunks):
                chunks.append(scene.add_point_cloud(
                    f"/overlay/tracks/gps/c{i:05d}", points if len(points) else np.zeros((1, 3), np.float32),
                    COLORS["gps"], point_size=size, point_shape="circle", precision="float32", point_shading="flat",
                    visible=bool(len(points))))
                continue
            if len(points):
                chunks[i].points = points
                chunks[i].colors = np.asarray(COLORS["gps"], dtype=np.uint8)
                chunks[i].point_size = size
            chunks[i].visible = bool(len(points))
        for handle in chunks[len(slices):]:
            handle.remove()
        del chunks[len(slices):]

    def _draw_crop(self, g: OverlayGeometry, on: dict[str, bool]) -> None:
        crop = self.nodes["crop"]
        shown = on["crop"] and g.crop is not None
        if shown:
            crop.points = square_segments(g.crop, Z_CROP)
        crop.visible = shown
def legend_html() -> str:
    def swatch(color: tuple[int, int, int], label: str, shape: str = "line") -> str:
        r, g, b = color
        style = (
            f"display:inline-block;width:14px;height:3px;background:rgb({r},{g},{b});vertical-align:middle;"
            "margin-right:6px"
            if shape == "line"
            else f"display:inline-block;width:7px;height:7px;border-radius:50%;background:rgb({r},{g},{b});"
            "vertical-align:middle;margin:0 10px 0 4px"
        )
        return f'<div style="font-size:12px;line-height:18px"><span style="{style}"></span>{label}</div>'

    stops = ",".join("#" + "".join(f"{int(c):02x}" for c in weight_ramp(np.array(t))) for t in np.linspace(0, 1, 6))
    turbo = f"linear-gradient(90deg,{stops})"
    particles = (
        '<div style="font-size:12px;line-height:18px"><span style="display:inline-block;width:40px;height:7px;'
        f'background:{turbo};vertical-align:middle;margin-right:6px"></span>particles: weight 10⁻³…1 × max</div>'
    )
    return "".join(
        [
            swatch(ESTIMATE_ARROW_COLOR, "estimate, heading, 2σ ellipse"),
            swatch(COLORS["estimate"], "estimate track"),
            swatch(COLORS["ground_truth"], "ground truth"),
            swatch(COLORS["dead_reckoning"], "dead reckoning (odometry)"),
            swatch(COLORS["whatif"], "what-if track (a second parameter set)"),
            swatch(COLORS["gps"], "GPS fixes", shape="dot"),
            swatch(COLORS["crop"], "aerial crop scored on"),
            particles,
        ]
    )
