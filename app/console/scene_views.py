"""One browser's map view: its state (`ClientView`), when it gets its next update (`schedule`), its
camera (checked: `read_camera`; fitted: `fit_height`, `set_camera`), its scale bar and its View folder.

A browser is one viser client. Each has its own settings (layers, most updates a second, follow the
robot), its own overlay nodes (`app.console.scene_layers.OverlayNodes`) and its own link monitor.
viser runs the connect and camera handlers of its clients on a thread pool, several at once: what is
here is safe under that, as long as the scene keeps its documented locks (`ClientView`).

A browser's camera message is client data: any watcher can send one with NaN, ∞ or zero in it.
`read_camera` checks every number the scene uses and raises `CameraFault` (a `ValueError` naming the
field) for a message the scene must ignore; the scene reports it as a client fault
(`app.console.client_faults`), never as an exception.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser

from app.console.bandwidth import LinkMonitor
from app.console.scene_geometry import Z_SCALE_BAR, nice_length_m, screen_to_ground
from app.console.scene_layers import LAYERS, OverlayNodes

__all__ = [
    "IDLE_PROBE_S",
    "NEAR_FRACTION",
    "CameraFault",
    "CameraReading",
    "ClientView",
    "add_view_widgets",
    "fit_height",
    "read_camera",
    "schedule",
    "set_camera",
    "status_html",
    "update_scale_bar",
]

NEAR_FRACTION = 0.05
"""A camera's near plane is this × its distance to the look-at point (fine depth for the overlays' cm heights)."""
IDLE_PROBE_S = 5.0
"""An idle browser's link is probed this often (the badge recovers while paused)."""
_RATE_WINDOW_S = 5.0  # updates per second are counted over this window


class ClientView:
    """One browser's map view: what it asked for, the scene nodes it has, and its link.

    Created by `MapScene` when a browser connects (read it with `MapScene.view`; change its settings
    with `MapScene.set_view`). Its mutable state belongs to the scene's render thread and the
    browser's probe thread, under the scene's lock; `camera_lock` serialises its camera handlers.

    Args:
        client: viser's handle of the browser.
        link: the `LinkMonitor` of its lag probes.
        overlay: its overlay nodes.
        max_rate_hz: the most map updates a second it asks for at first.
        clock: seconds, monotonic (`time.monotonic`; a test passes its own).

    Attributes:
        client: viser's handle of the browser.
        link: the `LinkMonitor` of its lag probes.
        overlay: its client-scoped overlay nodes (`OverlayNodes`).
        layers: layer key (`LAYERS`) → shown. Hidden layers are not sent.
        max_rate_hz: the most map updates a second it asked for.
        follow: its camera follows the estimate.
        drawn_version: version of the snapshot it was last sent (None: none yet).
        draws: updates sent to it.
        m_per_px: ground metres per screen pixel of its view (NaN until its camera reports).
        gui: its View folder's widgets by role (status, rate, follow, layer_<key>).
    """

    def __init__(self, client: viser.ClientHandle, link: LinkMonitor, overlay: OverlayNodes, *, max_rate_hz: float,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.client = client
        self.link = link
        self.overlay = overlay
        self.layers: dict[str, bool] = dict.fromkeys(LAYERS, True)
        self.max_rate_hz = float(max_rate_hz)
        self.follow = False
        self.drawn_version: int | None = None
        self.draws = 0
        self.m_per_px = math.nan
        self.closed = False
        self.dirty = True  # draw even if the snapshot did not change (settings, zoom, link state)
        self.in_flight = False  # an update (or idle probe) is waiting for its probe's answer
        self.next_due = 0.0
        self.probe_sent_at = 0.0
        self.last_probe = -math.inf
        self.probe_wanted = threading.Event()
        self.camera_lock = threading.Lock()
        self.draw_times: deque[float] = deque(maxlen=256)
        self.drawn_m_per_px = math.nan
        self.bar_key: tuple[float, float, float, float] | None = None
        self.page_report: tuple[float, bool] = (-math.inf, False)  # (when, degraded) last told the page
        self.gui: dict[str, Any] = {}
        self._clock = clock

    @property
    def updates_per_s(self) -> float:
        """Updates sent over the last few seconds, per second."""
        now = self._clock()
        return sum(now - t <= _RATE_WINDOW_S for t in self.draw_times) / _RATE_WINDOW_S


def schedule(views: Iterable[ClientView], latest_version: int | None,
             now: float) -> tuple[list[ClientView], list[ClientView], float | None]:
    """Which browsers get an update, and which an idle lag probe, at time `now` (under the scene's lock).

    A browser gets the newest snapshot when it has not drawn it (or its view changed) and its previous
    update's probe has answered, at most once per `LinkMonitor.period_s` of its rate; an idle browser
    gets a probe every `IDLE_PROBE_S`. The views returned are marked in flight: nothing more is sent
    to them until their probe answers.

    Args:
        views: the connected browsers' views.
        latest_version: the newest snapshot's version (None: none yet).
        now: the time (the scene's clock).

    Returns:
        (views to draw now, idle views to probe now, seconds until the next one is due or None).
    """
    draws, probes, wait_s = [], [], None
    for view in views:
        if view.in_flight or view.closed:
            continue
        if view.dirty or view.drawn_version != latest_version:
            at, target = view.next_due, draws
        else:
            at, target = view.last_probe + IDLE_PROBE_S, probes
        if at <= now:
            view.in_flight = True
            if target is draws:
                view.dirty = False
                view.next_due = now + view.link.period_s(view.max_rate_hz)
            target.append(view)
        else:
            wait_s = at - now if wait_s is None else min(wait_s, at - now)
    return draws, probes, wait_s


# ------------------------------------------------------------------------------------------ the camera


class CameraFault(ValueError):
    """A browser's camera message the scene cannot use (a client fault: it is ignored)."""


@dataclass(frozen=True)
class CameraReading:
    """A browser's camera as it last reported it, every number checked (see `read_camera`).

    Attributes:
        position, look_at: (3,) float64 world metres (distinct points, a finite distance apart).
        wxyz: (4,) float64 unit quaternion `R_world_camera` (OpenCV axes).
        fov_rad: vertical field of view, in (0, π).
        aspect: width / height of the view, > 0.
        image_height_px: the view's height in pixels, ≥ 1.
        near: its near plane as reported (finite or not: the scene sets it).
    """

    position: np.ndarray
    look_at: np.ndarray
    wxyz: np.ndarray
    fov_rad: float
    aspect: float
    image_height_px: int
    near: float

    @property
    def distance_m(self) -> float:
        """From the camera to its look-at point."""
        return float(np.linalg.norm(self.look_at - self.position))


def _finite_vector(value: Any, size: int, field: str) -> np.ndarray:
    try:
        vector = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise CameraFault(f"camera message: {field} is not a vector of numbers ({exc})") from None
    if vector.shape != (size,) or not np.isfinite(vector).all():
        raise CameraFault(f"camera message: {field} = {vector.tolist()[:8]} (need {size} finite numbers)")
    return vector


def read_camera(camera: viser.CameraHandle) -> CameraReading:
    """A browser's camera state, checked.

    Args:
        camera: viser's handle of the browser's camera (after its first report).

    Returns:
        Its `CameraReading`.

    Raises:
        CameraFault: a field is not finite or out of range (the message names it and its value).
    """
    position = _finite_vector(camera.position, 3, "position")
    look_at = _finite_vector(camera.look_at, 3, "look_at")
    wxyz = _finite_vector(camera.wxyz, 4, "wxyz")
    if not np.linalg.norm(wxyz) > 1e-9:
        raise CameraFault(f"camera message: wxyz = {wxyz.tolist()} (need a non-zero quaternion)")
    fov, height = float(camera.fov), camera.image_height
    if not 0.0 < fov < math.pi:
        raise CameraFault(f"camera message: fov = {fov!r} (need a vertical field of view in (0, π) radians)")
    if not isinstance(height, int | np.integer) or height < 1:
        raise CameraFault(f"camera message: image_height = {height!r} (need a positive number of pixels)")
    aspect = float(camera.aspect)
    if not (math.isfinite(aspect) and aspect > 0.0):
        raise CameraFault(f"camera message: aspect = {aspect!r} (need a finite width / height > 0)")
    distance = float(np.linalg.norm(look_at - position))
    if not 1e-9 < distance < math.inf:
        raise CameraFault(f"camera message: position {position.tolist()}, look_at {look_at.tolist()} (need distinct "
                          "points a finite distance apart)")
    return CameraReading(position=position, look_at=look_at, wxyz=wxyz / np.linalg.norm(wxyz), fov_rad=fov,
                         aspect=aspect, image_height_px=int(height), near=float(camera.near))


def fit_height(bounds_utm: np.ndarray | tuple[float, float, float, float], aspect: float, fov_rad: float) -> float:
    """Camera height at which a top-down view shows a whole map (5 % margin).

    Args:
        bounds_utm: the map's (west, south, east, north), metres.
        aspect: width / height of the view.
        fov_rad: its vertical field of view.
    """
    west, south, east, north = (float(v) for v in bounds_utm)
    tan_half = math.tan(fov_rad / 2.0)
    return 1.05 * max((north - south) / 2.0 / tan_half, (east - west) / 2.0 / (tan_half * max(aspect, 1e-3)))


def set_camera(camera: viser.CameraHandle, position: np.ndarray, look_at: np.ndarray) -> None:
    """Point a browser's camera: z up, from `position` at `look_at`."""
    camera.up_direction = (0.0, 0.0, 1.0)
    camera.position = tuple(float(v) for v in position)  # moves look_at along; set it next
    camera.look_at = tuple(float(v) for v in look_at)


def update_scale_bar(client: viser.ClientHandle, reading: CameraReading, view: ClientView) -> None:
    """A bar of a round length at the bottom-left of this browser's view (its own scene nodes)."""
    position, wxyz, fov, aspect = reading.position, reading.wxyz, reading.fov_rad, reading.aspect
    left = screen_to_ground(position, wxyz, fov, aspect, np.array([0.04, 0.95]))
    right = screen_to_ground(position, wxyz, fov, aspect, np.array([0.96, 0.95]))
    if left is None or right is None:
        return
    across = right - left
    width_m = float(np.hypot(*across))
    length = nice_length_m(0.22 * width_m)
    key = (round(float(left[0]), 2), round(float(left[1]), 2), round(length, 3), round(float(across[0]), 2))
    if key == view.bar_key:
        return
    view.bar_key = key
    direction = across / max(width_m, 1e-9)
    normal = np.array([-direction[1], direction[0]]) * 0.012 * width_m
    end = left + direction * length
    z = Z_SCALE_BAR
    bar = np.array(
        [[[*left, z], [*end, z]], [[*left, z], [*(left + normal), z]], [[*end, z], [*(end + normal), z]]],
        dtype=np.float32,
    )
    with client.atomic():
        client.scene.add_line_segments("/scale_bar/bar", bar, (245, 245, 245), thickness=3.0, thickness_units="screen")
        label = f"{length:g} m" if length < 1000 else f"{length / 1000:g} km"
        mid = left + direction * length / 2 + normal * 1.6
        client.scene.add_label("/scale_bar/label", label, position=(*mid, z), anchor="bottom-center",
                               font_screen_scale=0.9)


# ------------------------------------------------------------------------------------------ the View folder


def add_view_widgets(view: ClientView, *, max_rate_hz: float, on_change: Callable[..., None]) -> None:
    """The browser's own widgets: link readout, rate, follow, layers (into `view.gui`).

    Call inside the container they belong in (the scene's View folder, entered by one thread at a
    time: see `MapScene`).

    Args:
        view: the browser's view (its `max_rate_hz` is the rate shown at first).
        max_rate_hz: the most the rate slider offers.
        on_change: called as ``on_change(max_rate_hz=…)``, ``on_change(follow=…)`` or
            ``on_change(layers={key: shown})`` when the browser changes a widget.
    """
    gui = view.client.gui
    view.gui["status"] = gui.add_html(status_html(view, None, None))
    rate = gui.add_slider("Map updates /s", min=0.5, max=max_rate_hz, step=0.5, initial_value=view.max_rate_hz,
                          hint="The most map updates a second this browser gets (fewer on a slow link).")
    rate.on_update(lambda _: on_change(max_rate_hz=float(rate.value)))
    view.gui["rate"] = rate
    follow = gui.add_checkbox("Follow robot", False, hint="Keep the estimate in the centre of the view.")
    follow.on_update(lambda _: on_change(follow=bool(follow.value)))
    view.gui["follow"] = follow
    with gui.add_folder("Layers", expand_by_default=False):  # the browser's own folder: no other thread enters it
        for key, label in LAYERS.items():
            box = gui.add_checkbox(label, True, hint="Hidden layers are not sent to this browser.")
            box.on_update(lambda _, key=key, box=box: on_change(layers={key: bool(box.value)}))
            view.gui[f"layer_{key}"] = box


def status_html(view: ClientView, version: int | None, frame_index: int | None) -> str:
    """The link readout of a browser's View folder; its data attributes name the state it shows
    (`app.console.bandwidth.VERSION_MARKER`)."""
    link = view.link
    lag = "–" if link.rtt_s is None else (f"{1000 * link.rtt_s:.0f} ms" if link.rtt_s < 1 else f"{link.rtt_s:.1f} s")
    rate = f"{view.updates_per_s:.1f}/s of ≤ {view.max_rate_hz:g}/s"
    if link.degraded:
        badge = ('<span style="background:#451414;color:#fca5a5;border-radius:3px;padding:1px 6px;'
                 'font-weight:600">link degraded</span>')
    else:
        badge = '<span style="color:#22c55e">●</span> link ok'
    shown = ("" if version is None else version, "" if frame_index is None else frame_index)
    marker = f'data-bevpf-version="{shown[0]}" data-bevpf-frame="{shown[1]}"'
    return (f'<div {marker} style="font-size:12px;line-height:18px">{badge} · lag {lag}<br>'
            f'<span style="color:#8791a0">map updates {rate}</span></div>')
