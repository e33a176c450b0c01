"""Live frames from streamed messages: decode, validate, pair RGB with depth, interpolate odometry.

`FrameAssembler.submit(message)` takes the messages of `bevpf_core.live.schema` in arrival order
(from any thread) and never raises for bad input: every message ends as exactly one of *accepted*,
*rejected* (counted under a named reason, e.g. "rgb.corrupt", "odometry.jump") or, for a while,
*pending* (an image waiting for its partner or for odometry). `stats()` returns the counters, and
`received == accepted + rejected + pending` holds at all times.

* **Odometry** is integrated for every message: each accepted pose joins the history the frames are
  interpolated in. A pose that jumps (faster than `max_speed_m_s` / `max_yaw_rate_rad_s` plus a
  slack) or leaps ahead in time (more than `max_stamp_leap_s`) is held back: when the next
  message continues the old track it was a glitch (rejected, "odometry.jump"); when
  `reanchor_after` messages in a row continue the *new* track the source was reset, and the new
  track is joined on with zero motion across the jump (an odometry *re-anchor*).
* **Camera**: an RGB image and a depth image pair when their stamps differ by at most
  `source.depth_pair_tolerance_s`; the pair waits until odometry reaches its stamp, then becomes a
  `Frame` with the odometry pose interpolated along the SE(2) geodesic (gaps up to
  `source.interp_tolerance_s`), K from the source config or the last `camera_info`,
  `T_robot_camera` from the source config or the `camera_info`, and the GPS fix at that stamp.
* **GPS** fixes are projected to UTM (`utm_epsg`, else the zone of the first fix) and held for
  `source.gps_interp_tolerance_s` (interpolated when a later fix brackets the frame).
* **Frames** go into a `FrameSlot`: latest wins. When the network pipeline has not taken the
  previous frame yet, that one is dropped and counted (`frames_dropped`).

Convention:
    Stamps are int nanoseconds of the robot's clock; every stream's stamps must increase.
    Odometry poses are `(x, y, θ)` in the odometry frame; after a re-anchor, `Frame.odom_pose` is in
    the continued (integrated) frame, so increments between frames stay the robot's motion.
"""

from __future__ import annotations

import bisect
import math
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from bevpf_core.config.schema import SourceConfig
from bevpf_core.data.frame import Frame, GpsFix
from bevpf_core.data.interpolation import interpolate_linear, interpolate_se2
from bevpf_core.geo.utm import latlon_to_utm, utm_epsg_for
from bevpf_core.geometry import se2_np
from bevpf_core.live import codec
from bevpf_core.live.schema import (
    CameraInfoHeader,
    DepthHeader,
    GpsHeader,
    IngestLimits,
    IngestMessage,
    MessageRejected,
    OdometryHeader,
    RgbHeader,
    decode_message,
)

__all__ = ["AssemblerConfig", "AssemblerStats", "FrameAssembler", "FrameSlot", "Outcome", "Rejection"]

_NS = 1_000_000_000


class AssemblerConfig(BaseModel):
    """Plausibility limits and buffer sizes of a `FrameAssembler` (tolerances come from the source config)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_pending_images: int = Field(8, ge=1, description="RGB / depth images / pairs held per buffer.")
    odometry_history_s: float = Field(30.0, gt=0, description="Odometry kept for interpolation.")
    max_speed_m_s: float = Field(30.0, gt=0, description="Faster odometry motion is a jump.")
    max_yaw_rate_rad_s: float = Field(8.0, gt=0, description="Faster odometry rotation is a jump.")
    jump_slack_m: float = Field(0.5, ge=0, description="Position change always allowed between two poses.")
    jump_slack_rad: float = Field(0.5, ge=0, description="Heading change always allowed between two poses.")
    max_stamp_leap_s: float = Field(
        10.0, gt=0, description="Odometry more than this ahead of the last is held back like a jump; images "
        "more than this ahead of the newest odometry are refused."
    )
    reanchor_after: int = Field(5, ge=1, description="Consistent messages after a jump that confirm a reset.")
    gps_history_s: float = Field(60.0, gt=0, description="GPS fixes kept.")
    map_margin_m: float = Field(100.0, ge=0, description="GPS fixes farther outside the map bounds are refused.")
    check_depth_units: bool = Field(True, description="Refuse depth whose median is implausible for metres.")


@dataclass(frozen=True)
class Rejection:
    """One refused message.

    Attributes:
        reason: "<type>.<what>", e.g. "depth.empty".
        detail: in words, naming the field.
        type: the message type ("unknown" when it did not parse).
        stamp_ns: its stamp, or None.
        seq: the client's sequence number, or None.
    """

    reason: str
    detail: str
    type: str
    stamp_ns: int | None = None
    seq: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"reason": self.reason, "detail": self.detail, "type": self.type, "stamp_ns": self.stamp_ns,
                "seq": self.seq}


@dataclass(frozen=True)
class Outcome:
    """What one `submit` did.

    Attributes:
        type: the message type ("unknown" when it did not parse).
        status: "accepted", "pending" (waiting for a partner or odometry) or "rejected".
        rejections: every refusal this call decided: the message's own first (when rejected), then
            older pending messages it resolved (an RGB image that can no longer get depth, …).
        frames_emitted: frames put into the slot by this call.
    """

    type: str
    status: Literal["accepted", "pending", "rejected"]
    rejections: tuple[Rejection, ...] = ()
    frames_emitted: int = 0


@dataclass(frozen=True)
class AssemblerStats:
    """The counters of a `FrameAssembler` (a consistent snapshot).

    Attributes:
        received: message type → messages submitted ("unknown" for unparseable ones).
        accepted: message type → messages used (images: in an emitted frame).
        rejected: reason → messages refused.
        pending: messages held (images waiting, odometry held back after a jump).
        frames_emitted: frames put into the slot.
        frames_dropped: frames replaced in the slot before the pipeline took them (latest wins).
        frames_taken: frames the pipeline took.
        odometry_reanchors: odometry resets joined on.
        recent_rejections: the last refusals, newest last.
    """

    received: dict[str, int]
    accepted: dict[str, int]
    rejected: dict[str, int]
    pending: int
    frames_emitted: int
    frames_dropped: int
    frames_taken: int
    odometry_reanchors: int
    recent_rejections: tuple[Rejection, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready data."""
        return {
            "received": dict(self.received),
            "accepted": dict(self.accepted),
            "rejected": dict(self.rejected),
            "pending": self.pending,
            "frames_emitted": self.frames_emitted,
            "frames_dropped": self.frames_dropped,
            "frames_taken": self.frames_taken,
            "odometry_reanchors": self.odometry_reanchors,
            "recent_rejections": [r.to_dict() for r in self.recent_rejections],
        }


class FrameSlot:
    """Latest-wins hand-off of frames from the assembler (any thread) to the network pipeline.

    `put` replaces a frame the pipeline has not taken yet (counting it in `dropped`); `take` waits
    for a frame. Thread-safe.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._frame: Frame | None = None
        self._closed = False
        self.offered = 0
        self.dropped = 0
        self.taken = 0

    def put(self, frame: Frame) -> bool:
        """Offer a frame; returns True when it replaced (dropped) an untaken one. Ignored once closed."""
        with self._cond:
            if self._closed:
                return False
            replaced = self._frame is not None
            self.dropped += int(replaced)
            self.offered += 1
            self._frame = frame
            self._cond.notify_all()
            return replaced

    def take(self, timeout: float | None = None) -> Frame | None:
        """The latest frame, waiting up to `timeout` seconds (None: forever); None on timeout or close."""
        with self._cond:
            self._cond.wait_for(lambda: self._frame is not None or self._closed, timeout)
            frame, self._frame = self._frame, None
            self.taken += int(frame is not None)
            return frame

    @property
    def pending(self) -> bool:
        """A frame is waiting to be taken."""
        with self._cond:
            return self._frame is not None

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Wake every waiting `take` (they return None) and refuse later frames."""
        with self._cond:
            self._closed = True
            self._frame = None
            self._cond.notify_all()


@dataclass(eq=False)
class _Image:
    stamp_ns: int
    array: np.ndarray
    seq: int | None
    fate: Literal["accepted", "pending", "rejected"] = "pending"


@dataclass(eq=False)
class _Pair:
    rgb: _Image
    depth: _Image

    @property
    def stamp_ns(self) -> int:
        return self.rgb.stamp_ns


@dataclass
class _Odometry:
    """The odometry history (integrated frame) and the messages held back after a jump."""

    stamps_ns: list[int] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)  # integrated (3,)
    last_raw: np.ndarray | None = None
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))  # T_integrated_raw
    held: list[tuple[int, np.ndarray, int | None, str]] = field(default_factory=list)  # stamp, raw, seq, kind


def _is_rigid(T: np.ndarray) -> bool:
    R = T[:3, :3]
    return bool(
        np.allclose(R @ R.T, np.eye(3), atol=1e-6)
        and np.isclose(np.linalg.det(R), 1.0, atol=1e-6)
        and np.allclose(T[3], (0, 0, 0, 1))
    )


class FrameAssembler:
    """Turns streamed messages into `Frame`s (see the module docstring). Thread-safe.

    Args:
        source: tolerances, depth scale and range, and the optional `K` / `T_robot_camera`
            overrides (`SourceConfig`; the topics are the ROS bridge's business).
        config: plausibility limits and buffer sizes.
        limits: image size limits of the decoders and message limits of `submit_raw`.
        slot: where frames go (a new `FrameSlot` when None).
        utm_epsg: the UTM zone GPS fixes are projected to (the map's); None: the first fix's zone.
        bounds_utm: (west, south, east, north) of the map; GPS fixes more than `map_margin_m`
            outside are refused ("gps.outside_map"). None: no check.

    Attributes:
        slot: the `FrameSlot` the network pipeline takes frames from (e.g. through a `LiveLog`).

    Usage::

        assembler = FrameAssembler(source, utm_epsg=geomap.epsg, bounds_utm=geomap.bounds_utm)
        outcome = assembler.submit_raw(websocket_bytes)     # never raises for bad input
        frame = assembler.slot.take(timeout=0.5)            # the latest frame, or None
    """

    def __init__(
        self,
        source: SourceConfig | None = None,
        *,
        config: AssemblerConfig | None = None,
        limits: IngestLimits | None = None,
        slot: FrameSlot | None = None,
        utm_epsg: int | None = None,
        bounds_utm: tuple[float, float, float, float] | None = None,
    ) -> None:
        self.source = source or SourceConfig()
        self.config = config or AssemblerConfig()
        self.limits = limits or IngestLimits()
        self.slot = slot or FrameSlot()
        self._fixed_epsg = utm_epsg
        self._bounds = None if bounds_utm is None else tuple(float(v) for v in bounds_utm)
        self._K_config = None if self.source.K is None else np.asarray(self.source.K, dtype=np.float64)
        self._T_config = None if self.source.T_robot_camera is None else np.asarray(self.source.T_robot_camera, float)
        if self._K_config is not None and self._K_config.shape != (3, 3):
            raise ValueError(f"source config K must be 3×3, got shape {self._K_config.shape}")
        if self._T_config is not None and (self._T_config.shape != (4, 4) or not _is_rigid(self._T_config)):
            raise ValueError(
                f"source config T_robot_camera must be a rigid 4×4 transform, got {self.source.T_robot_camera}"
            )
        self._lock = threading.Lock()
        self._received: dict[str, int] = {}
        self._accepted: dict[str, int] = {}
        self._rejected: dict[str, int] = {}
        self._recent: deque[Rejection] = deque(maxlen=20)
        self._decided: list[Rejection] = []  # refusals of the current call
        self._emitted = 0  # frames of the current call
        self._frames_emitted = 0
        self._reanchors = 0
        self._clear_streams()

    def _clear_streams(self) -> None:
        self._rgb: list[_Image] = []
        self._depth: list[_Image] = []
        self._pairs: list[_Pair] = []
        self._odom = _Odometry()
        self._last_stamp: dict[str, int] = {}
        self._last_frame_ns: int | None = None
        self._gps_ns: list[int] = []
        self._gps_xy: list[np.ndarray] = []
        self._gps_cov: list[np.ndarray] = []
        self._gps_epsg = self._fixed_epsg
        self._K_info: np.ndarray | None = None
        self._K_size: tuple[int, int] | None = None
        self._T_info: np.ndarray | None = None

    # ------------------------------------------------------------------------------------ public

    def submit_raw(self, data: bytes | str) -> Outcome:
        """Parse one websocket message (`schema.decode_message`) and `submit` it; never raises for bad input."""
        try:
            message = decode_message(data, self.limits)
        except MessageRejected as exc:
            return self.reject_unparsed(exc)
        return self.submit(message)

    def reject_unparsed(self, error: MessageRejected) -> Outcome:
        """Count a message that did not parse (for callers that parse themselves, e.g. with other limits)."""
        kind = error.reason.partition(".")[0]
        kind = "unknown" if kind == "message" else kind
        rejection = Rejection(error.reason, error.detail, kind)
        with self._lock:
            self._decided = []
            self._count(self._received, kind)
            self._reject(rejection)
        return Outcome(kind, "rejected", (rejection,))

    def submit(self, message: IngestMessage) -> Outcome:
        """Handle one parsed message; never raises for bad input (see the module docstring)."""
        header = message.header
        kind = header.type
        decoded: np.ndarray | None = None
        early: Rejection | None = None
        try:  # decode outside the lock: other connections go on meanwhile
            if isinstance(header, RgbHeader):
                decoded = codec.decode_rgb(message.payload, header.encoding, self.limits)
            elif isinstance(header, DepthHeader):
                decoded = codec.decode_depth(
                    message.payload,
                    header,
                    self.limits,
                    max_depth_m=self.source.max_depth_m,
                    default_scale_m_per_unit=self.source.depth_scale_m_per_unit,
                    check_units=self.config.check_depth_units,
                )
        except MessageRejected as exc:
            early = Rejection(exc.reason, exc.detail, kind, header.stamp_ns, header.seq)
        with self._lock:
            self._count(self._received, kind)
            self._decided = []
            self._emitted = 0
            image: _Image | None = None
            if early is not None:
                self._reject(early)
                status = "rejected"
            elif isinstance(header, RgbHeader | DepthHeader):
                image = self._on_image(header, decoded)
                status = "rejected" if image is None else "pending"
            elif isinstance(header, OdometryHeader):
                status = self._on_odometry(header)
            elif isinstance(header, GpsHeader):
                status = self._on_gps(header)
            elif isinstance(header, CameraInfoHeader):
                status = self._on_camera_info(header)
            else:  # status_request: nothing to assemble
                self._count(self._accepted, kind)
                status = "accepted"
            if status != "rejected":
                self._emit_ready()
            if image is not None:
                status = image.fate
            return Outcome(kind, status, tuple(self._decided), self._emitted)

    def stats(self) -> AssemblerStats:
        """The counters now."""
        with self._lock:
            pending = len(self._rgb) + len(self._depth) + 2 * len(self._pairs) + len(self._odom.held)
            return AssemblerStats(
                received=dict(self._received),
                accepted=dict(self._accepted),
                rejected=dict(self._rejected),
                pending=pending,
                frames_emitted=self._frames_emitted,
                frames_dropped=self.slot.dropped,
                frames_taken=self.slot.taken,
                odometry_reanchors=self._reanchors,
                recent_rejections=tuple(self._recent),
            )

    def reset(self) -> None:
        """Forget every stream (after the robot restarts, e.g. its clock): pending messages are
        rejected as "<type>.reset"; counters are kept."""
        with self._lock:
            self._decided = []
            for img, kind in [*((i, "rgb") for i in self._rgb), *((i, "depth") for i in self._depth)]:
                self._reject(Rejection(f"{kind}.reset", "the assembler was reset", kind, img.stamp_ns, img.seq))
            for pair in self._pairs:
                self._reject_pair(pair, "reset", "the assembler was reset")
            for stamp, _, seq, _ in self._odom.held:
                self._reject(Rejection("odometry.reset", "the assembler was reset", "odometry", stamp, seq))
            self._clear_streams()

    # ---------------------------------------------------------------------------------- counting

    @staticmethod
    def _count(table: dict[str, int], key: str, n: int = 1) -> None:
        table[key] = table.get(key, 0) + n

    def _reject(self, rejection: Rejection) -> None:
        self._count(self._rejected, rejection.reason)
        self._recent.append(rejection)
        self._decided.append(rejection)

    def _reject_image(self, kind: str, image: _Image, what: str, detail: str) -> None:
        image.fate = "rejected"
        self._reject(Rejection(f"{kind}.{what}", detail, kind, image.stamp_ns, image.seq))

    def _reject_pair(self, pair: _Pair, what: str, detail: str) -> None:
        self._reject_image("rgb", pair.rgb, what, detail)
        self._reject_image("depth", pair.depth, what, detail)

    # ---------------------------------------------------------------------------------- streams

    def _check_increasing(self, kind: str, stamp_ns: int, seq: int | None) -> bool:
        last = self._last_stamp.get(kind)
        if last is not None and stamp_ns <= last:
            self._reject(Rejection(
                f"{kind}.stamp_not_increasing",
                f"field 'stamp_ns' {stamp_ns} is not after the previous {kind} stamp {last} "
                f"({(stamp_ns - last) / _NS:+.6f} s)",
                kind, stamp_ns, seq,
            ))
            return False
        return True

    def _on_image(self, header: RgbHeader | DepthHeader, array: np.ndarray) -> _Image | None:
        """Buffer or pair a decoded image; returns it (its `fate` is updated later), None when refused."""
        kind, t = header.type, header.stamp_ns
        if not self._check_increasing(kind, t, header.seq):
            return None
        newest_odom = self._odom.stamps_ns[-1] if self._odom.stamps_ns else None
        if newest_odom is not None and t > newest_odom + self.config.max_stamp_leap_s * _NS:
            self._reject(Rejection(
                f"{kind}.stamp_ahead_of_odometry",
                f"field 'stamp_ns' is {(t - newest_odom) / _NS:.3f} s after the newest odometry "
                f"(max_stamp_leap_s = {self.config.max_stamp_leap_s})",
                kind, t, header.seq,
            ))
            return None
        self._last_stamp[kind] = t
        image = _Image(t, array, header.seq)
        tol = round(self.source.depth_pair_tolerance_s * _NS)
        if kind == "rgb":
            mine, other, other_kind = self._rgb, self._depth, "depth"
        else:
            mine, other, other_kind = self._depth, self._rgb, "rgb"
        # Images of the other stream older than t - tol can no longer find a partner (stamps increase).
        while other and other[0].stamp_ns < t - tol:
            lost = other.pop(0)
            what = "no_depth" if other_kind == "rgb" else "unpaired"
            self._reject_image(
                other_kind, lost, what, f"no {kind} image within ±{self.source.depth_pair_tolerance_s} s"
            )
        best = min(other, key=lambda o: abs(o.stamp_ns - t), default=None)
        if best is not None and abs(best.stamp_ns - t) <= tol:
            other.remove(best)
            rgb, depth = (image, best) if kind == "rgb" else (best, image)
            if rgb.array.shape[:2] != depth.array.shape:
                pair = _Pair(rgb, depth)
                self._reject_pair(
                    pair, "pair_size_mismatch",
                    f"RGB {rgb.array.shape[1]}×{rgb.array.shape[0]} and depth "
                    f"{depth.array.shape[1]}×{depth.array.shape[0]} differ; depth must be registered to RGB",
                )
                return image
            self._pairs.append(_Pair(rgb, depth))
            while len(self._pairs) > self.config.max_pending_images:
                self._reject_pair(self._pairs.pop(0), "no_odometry", "odometry did not reach the frame's stamp")
            return image
        mine.append(image)
        while len(mine) > self.config.max_pending_images:
            lost = mine.pop(0)
            self._reject_image(
                kind, lost, "no_depth" if kind == "rgb" else "unpaired", f"no {other_kind} image arrived for it"
            )
        return image

    def _jump(self, t_a: int, pose_a: np.ndarray, t_b: int, pose_b: np.ndarray) -> str | None:
        """None when pose_b follows pose_a plausibly, else "leap" (far ahead in time) or "jump"."""
        dt = (t_b - t_a) / _NS
        if dt > self.config.max_stamp_leap_s:
            return "leap"
        c = self.config
        dist = math.hypot(pose_b[0] - pose_a[0], pose_b[1] - pose_a[1])
        dyaw = abs(float(se2_np.wrap_angle(pose_b[2] - pose_a[2])))
        if dist > c.max_speed_m_s * dt + c.jump_slack_m or dyaw > c.max_yaw_rate_rad_s * dt + c.jump_slack_rad:
            return "jump"
        return None

    def _append_odometry(self, t: int, raw: np.ndarray) -> None:
        odom = self._odom
        odom.stamps_ns.append(t)
        odom.poses.append(se2_np.compose(odom.offset, raw) if odom.offset.any() else raw.copy())
        odom.last_raw = raw
        horizon = t - round(self.config.odometry_history_s * _NS)
        cut = bisect.bisect_left(odom.stamps_ns, horizon)
        if cut > 0 and len(odom.stamps_ns) - cut >= 2:
            del odom.stamps_ns[:cut], odom.poses[:cut]
        self._count(self._accepted, "odometry")

    def _on_odometry(self, header: OdometryHeader) -> str:
        t, seq = header.stamp_ns, header.seq
        raw = np.array([header.x, header.y, se2_np.wrap_angle(header.yaw)], dtype=np.float64)
        odom = self._odom
        if odom.last_raw is None:
            self._last_stamp["odometry"] = t
            self._append_odometry(t, raw)
            return "accepted"
        last_t = self._last_stamp["odometry"]
        if t <= last_t:
            self._reject(Rejection(
                "odometry.stamp_not_increasing",
                f"field 'stamp_ns' {t} is not after the previous odometry stamp {last_t} ({(t - last_t) / _NS:+.6f} s)",
                "odometry", t, seq,
            ))
            return "rejected"
        from_old = self._jump(last_t, odom.last_raw, t, raw)
        if from_old is None:  # continues the accepted track: anything held was a glitch
            self._release_held("the next message continued the previous track")
            self._last_stamp["odometry"] = t
            self._append_odometry(t, raw)
            return "accepted"
        held = odom.held
        if held and t > held[-1][0] and self._jump(held[-1][0], held[-1][1], t, raw) is None:
            held.append((t, raw, seq, held[0][3]))
            if len(held) >= self.config.reanchor_after:
                self._reanchor()
                return "accepted"
            return "pending"
        self._release_held("a later message jumped again")
        odom.held = [(t, raw, seq, from_old)]
        return "pending"

    def _release_held(self, why: str) -> None:
        """Reject the odometry held back after a jump: it was a glitch."""
        for stamp, _, seq, what in self._odom.held:
            self._reject(Rejection(
                "odometry.jump", f"a {what} of the odometry pose (more than the plausible motion); {why}",
                "odometry", stamp, seq,
            ))
        self._odom.held = []

    def _reanchor(self) -> None:
        """Join the held track on: after a position jump with zero motion across it; after a leap in
        time (the pose itself plausible) unchanged."""
        odom = self._odom
        first_t, first_raw, _, what = odom.held[0]
        if what == "jump":
            T_int_last = odom.poses[-1]
            odom.offset = se2_np.compose(T_int_last, se2_np.inverse(first_raw))
        held, odom.held = odom.held, []
        for stamp, raw, _, _ in held:
            self._last_stamp["odometry"] = stamp
            self._append_odometry(stamp, raw)
        self._reanchors += 1

    def _on_gps(self, header: GpsHeader) -> str:
        t, seq = header.stamp_ns, header.seq
        if not header.has_fix:
            self._reject(Rejection("gps.no_fix", "field 'has_fix' is false", "gps", t, seq))
            return "rejected"
        if not self._check_increasing("gps", t, seq):
            return "rejected"
        try:
            epsg = self._gps_epsg or utm_epsg_for(header.latitude_deg, header.longitude_deg)
        except ValueError as exc:
            self._reject(Rejection("gps.outside_utm", f"fields latitude_deg/longitude_deg: {exc}", "gps", t, seq))
            return "rejected"
        e, n, _ = latlon_to_utm(header.latitude_deg, header.longitude_deg, epsg)
        xy = np.array([float(e), float(n)])
        if not np.isfinite(xy).all():
            self._reject(Rejection("gps.outside_utm", f"the fix does not project to EPSG:{epsg}", "gps", t, seq))
            return "rejected"
        if self._bounds is not None:
            west, south, east, north = self._bounds
            m = self.config.map_margin_m
            if not (west - m <= xy[0] <= east + m and south - m <= xy[1] <= north + m):
                self._reject(Rejection(
                    "gps.outside_map",
                    f"fix ({header.latitude_deg:.7f}, {header.longitude_deg:.7f}) = UTM ({xy[0]:.1f}, {xy[1]:.1f}) "
                    f"is more than {m} m outside the map bounds",
                    "gps", t, seq,
                ))
                return "rejected"
        self._gps_epsg = epsg
        self._last_stamp["gps"] = t
        cov = np.full((2, 2), np.nan) if header.cov_en_m2 is None else np.asarray(header.cov_en_m2, dtype=np.float64)
        self._gps_ns.append(t)
        self._gps_xy.append(xy)
        self._gps_cov.append(cov)
        cut = bisect.bisect_left(self._gps_ns, t - round(self.config.gps_history_s * _NS))
        if cut > 0 and len(self._gps_ns) - cut >= 2:
            del self._gps_ns[:cut], self._gps_xy[:cut], self._gps_cov[:cut]
        self._count(self._accepted, "gps")
        return "accepted"

    def _on_camera_info(self, header: CameraInfoHeader) -> str:
        K = np.asarray(header.K, dtype=np.float64)
        if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], (0.0, 0.0, 1.0)) and K[1, 0] == 0):
            self._reject(Rejection(
                "camera_info.invalid_K", f"field 'K' = {K.tolist()} is not a calibrated pinhole matrix",
                "camera_info", header.stamp_ns, header.seq,
            ))
            return "rejected"
        T = None
        if header.T_robot_camera is not None:
            T = np.asarray(header.T_robot_camera, dtype=np.float64)
            if not _is_rigid(T):
                self._reject(Rejection(
                    "camera_info.invalid_extrinsic",
                    f"field 'T_robot_camera' = {T.tolist()} is not a rigid transform",
                    "camera_info", header.stamp_ns, header.seq,
                ))
                return "rejected"
        self._K_info, self._K_size = K, (header.width, header.height)
        if T is not None:
            self._T_info = T
        self._count(self._accepted, "camera_info")
        return "accepted"

    # ----------------------------------------------------------------------------------- frames

    def _gps_at(self, t: int) -> GpsFix | None:
        if not self._gps_ns:
            return None
        gap = round(self.source.gps_interp_tolerance_s * _NS)
        i = bisect.bisect_right(self._gps_ns, t)  # fixes [0, i) are at or before t
        if 0 < i < len(self._gps_ns):
            stamps = np.array(self._gps_ns[i - 1 : i + 1], dtype=np.int64)
            xy, ok = interpolate_linear(np.array([t]), stamps, np.stack(self._gps_xy[i - 1 : i + 1]), gap)
            if ok[0]:
                cov, _ = interpolate_linear(np.array([t]), stamps, np.stack(self._gps_cov[i - 1 : i + 1]), gap)
                return GpsFix(xy_utm=xy[0], cov_xy_m2=cov[0], epsg=int(self._gps_epsg))
        if i > 0 and t - self._gps_ns[i - 1] <= gap:  # hold the last fix (a live frame cannot wait for the next)
            return GpsFix(self._gps_xy[i - 1].copy(), self._gps_cov[i - 1].copy(), int(self._gps_epsg))
        return None

    def _emit_ready(self) -> None:
        """Emit the pairs that odometry now covers, oldest first."""
        odom = self._odom
        while self._pairs:
            pair = self._pairs[0]
            t = pair.stamp_ns
            if not odom.stamps_ns or odom.stamps_ns[-1] < t:
                return  # wait for odometry to reach the stamp
            self._pairs.pop(0)
            if self._last_frame_ns is not None and t <= self._last_frame_ns:
                self._reject_pair(pair, "stale", "older than a frame already emitted")
                continue
            if t < odom.stamps_ns[0]:
                self._reject_pair(pair, "no_odometry", "before the odometry history kept")
                continue
            i = bisect.bisect_left(odom.stamps_ns, t)
            lo = max(i - 1, 0)
            pose, ok = interpolate_se2(
                np.array([t]), np.array(odom.stamps_ns[lo : i + 1], dtype=np.int64),
                np.stack(odom.poses[lo : i + 1]), round(self.source.interp_tolerance_s * _NS),
            )
            if not ok[0]:
                gap = (odom.stamps_ns[i] - odom.stamps_ns[lo]) / _NS
                self._reject_pair(
                    pair, "odometry_gap",
                    f"the odometry around the frame has a gap of {gap:.3f} s > interp_tolerance_s = "
                    f"{self.source.interp_tolerance_s}",
                )
                continue
            h, w = pair.rgb.array.shape[:2]
            K = self._K_config if self._K_config is not None else self._K_info
            if K is None:
                self._reject_pair(pair, "no_intrinsics", "no camera_info received and the source config sets no K")
                continue
            if self._K_config is None and self._K_size != (w, h):
                self._reject_pair(
                    pair, "intrinsics_size_mismatch",
                    f"camera_info is for {self._K_size[0]}×{self._K_size[1]} images, the RGB image is {w}×{h}",
                )
                continue
            T = self._T_config if self._T_config is not None else self._T_info
            if T is None:
                self._reject_pair(
                    pair, "no_extrinsic",
                    "no T_robot_camera: set it in the source config or send it in camera_info",
                )
                continue
            frame = Frame(
                timestamp_s=t / _NS,
                rgb=pair.rgb.array,
                depth_m=pair.depth.array,
                K=K.copy(),
                T_robot_camera=T.copy(),
                odom_pose=np.asarray(pose[0], dtype=np.float64),
                gt_pose_utm=None,
                gps=self._gps_at(t),
            )
            self._last_frame_ns = t
            pair.rgb.fate = pair.depth.fate = "accepted"
            self._count(self._accepted, "rgb")
            self._count(self._accepted, "depth")
            self._frames_emitted += 1
            self._emitted += 1
            self.slot.put(frame)

    def __repr__(self) -> str:
        s = self.stats()
        return f"FrameAssembler({s.frames_emitted} frames, {sum(s.rejected.values())} rejected, {s.pending} pending)"

