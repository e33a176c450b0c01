"""The robot side of the live ingest: a websocket client, and the replay of a recorded log as live.

`IngestClient(url, token)` connects to the console's `/api/ingest` endpoint and sends the messages
of `bevpf_core.live.schema` (encoding images on the way); `replay_log(log, client, rate)` replays
any `Log` (e.g. a bag opened with `bevpf_core.data.open_log`) at real time × `rate`, sending the
log's own odometry and GPS streams at their own rates where they are denser than the frames
(`read_bag_streams`).

Usage::

    with IngestClient("ws://robot-console:8080/api/ingest", token="…") as client:
        client.send_camera_info(stamp_ns, K, width, height, T_robot_camera=T)
        client.send_odometry(stamp_ns, x, y, yaw)
        client.send_rgb(stamp_ns, rgb)            # (H, W, 3) uint8 → JPEG
        client.send_depth(stamp_ns, depth_m)      # (H, W) float32 metres → 16-bit PNG in mm
        print(client.status().assembler)          # the server's counters

Not thread-safe: send from one thread (the ROS 2 bridge has one sender thread).
"""

from __future__ import annotations

import math
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bevpf_core.config.schema import SourceConfig
from bevpf_core.data.frame import Frame, Log
from bevpf_core.geo.utm import utm_to_latlon
from bevpf_core.live import codec
from bevpf_core.live.schema import (
    SCHEMA_VERSION,
    CameraInfoHeader,
    DepthHeader,
    GpsHeader,
    IngestMessage,
    OdometryHeader,
    RgbHeader,
    StatusReply,
    StatusRequest,
    Welcome,
    decode_server_message,
    encode_message,
)

__all__ = [
    "GpsStream",
    "IngestClient",
    "IngestConnectionError",
    "OdometryStream",
    "Outbox",
    "ReplayReport",
    "ReplayStreams",
    "read_bag_streams",
    "replay_log",
]

_NS = 1_000_000_000


class IngestConnectionError(ConnectionError):
    """The ingest endpoint refused or dropped the connection (the message says why)."""


class IngestClient:
    """A websocket connection to the console's ingest endpoint.

    Args:
        url: e.g. "ws://host:8080/api/ingest" (wss:// for TLS).
        token: the operator token, sent as `Authorization: Bearer <token>`; None: no header.
        open_timeout: seconds to connect and receive the server's `welcome`.

    Attributes:
        welcome: the server's `Welcome` (schema version, limits).
        last_status: the latest `StatusReply` the server sent (after rejections or on `status()`).
        messages_sent, bytes_sent: counters.

    Raises:
        IngestConnectionError: the server is unreachable, refused the handshake (e.g. 403: a wrong
            token) or speaks another schema version.
    """

    def __init__(self, url: str, token: str | None = None, *, open_timeout: float = 10.0) -> None:
        from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus, InvalidURI
        from websockets.sync.client import connect

        self._link_errors = (ConnectionClosed, OSError)
        headers = {"Authorization": f"Bearer {token}"} if token else None
        try:
            # No permessage-deflate: the payloads are JPEG / PNG already.
            self._ws = connect(url, additional_headers=headers, open_timeout=open_timeout, compression=None,
                               max_size=2**20, max_queue=None)
        except InvalidStatus as exc:
            code = exc.response.status_code
            hint = " (unauthorized: check the token)" if code in (401, 403) else ""
            raise IngestConnectionError(f"{url}: the server refused the websocket with HTTP {code}{hint}") from None
        except InvalidURI as exc:
            raise IngestConnectionError(f"{url}: not a websocket URL ({exc})") from None
        except (OSError, InvalidHandshake, TimeoutError) as exc:
            raise IngestConnectionError(f"{url}: cannot connect ({exc})") from None
        self.url = url
        self.last_status: StatusReply | None = None
        self.messages_sent = 0
        self.bytes_sent = 0
        self._seq = 0
        try:
            first = decode_server_message(self._ws.recv(timeout=open_timeout))
        except (TimeoutError, ValueError) as exc:
            self._ws.close()
            raise IngestConnectionError(f"{url}: no welcome from the server ({exc})") from None
        if not isinstance(first, Welcome) or first.schema_version != SCHEMA_VERSION:
            self._ws.close()
            raise IngestConnectionError(
                f"{url}: the server speaks {first!r}; this client speaks schema {SCHEMA_VERSION}"
            )
        self.welcome = first

    # ----------------------------------------------------------------------------------- sending

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _drain(self) -> None:
        """Read what the server sent meanwhile (status after rejections), without waiting."""
        while True:
            try:
                data = self._ws.recv(timeout=0)
            except TimeoutError:
                return
            except self._link_errors as exc:
                raise IngestConnectionError(f"{self.url}: connection lost ({exc})") from None
            reply = decode_server_message(data)
            if isinstance(reply, StatusReply):
                self.last_status = reply

    def send_raw(self, data: bytes | str) -> None:
        """Send one already framed message (`schema.encode_message`) as is.

        Raises:
            ValueError: larger than the server's `max_message_bytes`.
            IngestConnectionError: the connection is gone.
        """
        if len(data) > self.welcome.max_message_bytes:
            raise ValueError(
                f"message of {len(data)} B exceeds the server's max_message_bytes = {self.welcome.max_message_bytes}"
            )
        self._drain()
        try:
            self._ws.send(data)
        except self._link_errors as exc:
            raise IngestConnectionError(f"{self.url}: connection lost ({exc})") from None
        self.messages_sent += 1
        self.bytes_sent += len(data)

    def send(self, message: IngestMessage) -> None:
        """Send a message built elsewhere (e.g. by `bevpf_core.live.ros2`)."""
        self.send_raw(message.encode())

    def send_rgb(
        self,
        stamp_ns: int,
        image: np.ndarray | bytes,
        *,
        encoding: str = "jpeg",
        jpeg_quality: int = 90,
        frame_id: str | None = None,
    ) -> None:
        """Send a colour image.

        Args:
            stamp_ns: robot-clock stamp (int ns).
            image: (H, W, 3) uint8 RGB (encoded here), or the bytes of a JPEG / PNG file.
            encoding: "jpeg" or "png" (of the array, or what the bytes are).
            jpeg_quality: JPEG quality when encoding an array.
            frame_id: the camera frame name (informational).
        """
        payload = image if isinstance(image, bytes) else codec.encode_rgb(image, encoding, jpeg_quality=jpeg_quality)
        header = RgbHeader(stamp_ns=int(stamp_ns), encoding=encoding, frame_id=frame_id, seq=self._next_seq())
        self.send_raw(encode_message(header, payload))

    def send_depth(
        self,
        stamp_ns: int,
        depth: np.ndarray | bytes,
        *,
        encoding: str = "png16",
        scale_m_per_unit: float | None = None,
        width: int | None = None,
        height: int | None = None,
        frame_id: str | None = None,
    ) -> None:
        """Send a depth image registered to the colour camera.

        Args:
            stamp_ns: robot-clock stamp (int ns).
            depth: (H, W) float metres (encoded here; 0 / NaN invalid), or the payload bytes.
            encoding: "png16" (units of `scale_m_per_unit`, 0.001 = mm when None) or "float32".
            scale_m_per_unit: png16 scale; None: millimetres here, the server's source config there.
            width, height: required with float32 bytes (taken from the array otherwise).
            frame_id: informational.
        """
        if isinstance(depth, bytes):
            payload = depth
        else:
            payload = codec.encode_depth(depth, encoding, scale_m_per_unit=scale_m_per_unit or 0.001)
            height, width = np.shape(depth)
            scale_m_per_unit = (scale_m_per_unit or 0.001) if encoding == "png16" else None
        header = DepthHeader(
            stamp_ns=int(stamp_ns), encoding=encoding, width=width, height=height,
            scale_m_per_unit=scale_m_per_unit, frame_id=frame_id, seq=self._next_seq(),
        )
        self.send_raw(encode_message(header, payload))

    def send_odometry(self, stamp_ns: int, x: float, y: float, yaw: float, *, frame_id: str | None = None) -> None:
        """Send a planar odometry pose (metres, radians CCW, odometry frame)."""
        header = OdometryHeader(
            stamp_ns=int(stamp_ns), x=float(x), y=float(y), yaw=float(yaw), frame_id=frame_id, seq=self._next_seq()
        )
        self.send_raw(header.model_dump_json(exclude_none=True))

    def send_camera_info(
        self,
        stamp_ns: int,
        K: np.ndarray,
        width: int,
        height: int,
        *,
        T_robot_camera: np.ndarray | None = None,
        distortion: np.ndarray | None = None,
        frame_id: str | None = None,
    ) -> None:
        """Send the colour camera's intrinsics (3×3 `K`) and, optionally, its extrinsic `T_robot_camera` (4×4)."""
        header = CameraInfoHeader(
            stamp_ns=int(stamp_ns),
            width=int(width),
            height=int(height),
            K=np.asarray(K, dtype=np.float64).reshape(3, 3).tolist(),
            T_robot_camera=None if T_robot_camera is None else np.asarray(T_robot_camera, float).reshape(4, 4).tolist(),
            distortion=None if distortion is None else [float(v) for v in np.ravel(distortion)],
            frame_id=frame_id,
            seq=self._next_seq(),
        )
        self.send_raw(header.model_dump_json(exclude_none=True))

    def send_gps(
        self,
        stamp_ns: int,
        latitude_deg: float,
        longitude_deg: float,
        *,
        altitude_m: float | None = None,
        cov_en_m2: np.ndarray | None = None,
        has_fix: bool = True,
        frame_id: str | None = None,
    ) -> None:
        """Send a GNSS fix (WGS 84 degrees; `cov_en_m2` the 2×2 east/north covariance, None or NaN: unknown)."""
        cov = None
        if cov_en_m2 is not None and np.isfinite(cov_en_m2).all():
            cov = np.asarray(cov_en_m2, dtype=np.float64).reshape(2, 2).tolist()
        header = GpsHeader(
            stamp_ns=int(stamp_ns), latitude_deg=float(latitude_deg), longitude_deg=float(longitude_deg),
            altitude_m=altitude_m, cov_en_m2=cov, has_fix=bool(has_fix), frame_id=frame_id, seq=self._next_seq(),
        )
        self.send_raw(header.model_dump_json(exclude_none=True))

    def status(self, timeout: float = 10.0) -> StatusReply:
        """Ask the server for its counters; the answer comes after every message sent before.

        Raises:
            TimeoutError: no answer within `timeout` seconds.
        """
        seq = self._next_seq()
        self.send_raw(StatusRequest(seq=seq).model_dump_json(exclude_none=True))
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"{self.url}: no status answer within {timeout} s")
            try:
                reply = decode_server_message(self._ws.recv(timeout=left))
            except TimeoutError:
                continue
            except self._link_errors as exc:
                raise IngestConnectionError(f"{self.url}: connection lost ({exc})") from None
            if isinstance(reply, StatusReply):
                self.last_status = reply
                if reply.seq == seq:
                    return reply

    def close(self) -> None:
        """Close the connection (idempotent)."""
        self._ws.close()

    def __enter__(self) -> IngestClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Outbox:
    """A thread-safe send queue for a robot's link: odometry, GPS and camera info in order, images
    latest-wins.

    Producers (ROS callbacks) `put`; one sender thread `get`s and sends. Stream messages are never
    dropped unless `max_messages` are waiting (the link is down); images keep at most `max_images`
    per type waiting, dropping the oldest, so a slow link sends recent frames and RGB / depth of one
    stamp stay together.

    Attributes:
        dropped: message type → messages dropped here.
    """

    def __init__(self, *, max_images: int = 2, max_messages: int = 10_000) -> None:
        if max_images < 1 or max_messages < 1:
            raise ValueError(f"max_images and max_messages must be ≥ 1, got {max_images}, {max_messages}")
        self._cond = threading.Condition()
        self._stream: deque[IngestMessage] = deque()
        self._images: dict[str, deque[IngestMessage]] = {"rgb": deque(), "depth": deque()}
        self._max_images = max_images
        self._max_messages = max_messages
        self.dropped: dict[str, int] = {}

    def put(self, message: IngestMessage) -> None:
        with self._cond:
            queue = self._images.get(message.type, self._stream)
            limit = self._max_images if queue is not self._stream else self._max_messages
            while len(queue) >= limit:
                lost = queue.popleft()
                self.dropped[lost.type] = self.dropped.get(lost.type, 0) + 1
            queue.append(message)
            self._cond.notify()

    def get(self, timeout: float | None = None) -> IngestMessage | None:
        """The next message to send: stream messages first, then the oldest waiting image; None on timeout."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._stream or any(self._images.values()), timeout):
                return None
            if self._stream:
                return self._stream.popleft()
            waiting = [q for q in self._images.values() if q]
            return min(waiting, key=lambda q: q[0].header.stamp_ns).popleft()

    def __len__(self) -> int:
        with self._cond:
            return len(self._stream) + sum(len(q) for q in self._images.values())

    def clear_images(self) -> None:
        """Drop the waiting images (after a reconnect they are stale), counting them."""
        with self._cond:
            for kind, queue in self._images.items():
                if queue:
                    self.dropped[kind] = self.dropped.get(kind, 0) + len(queue)
                    queue.clear()


# ------------------------------------------------------------------------------------------ replay


@dataclass(frozen=True)
class OdometryStream:
    """Odometry samples: (N,) int64 stamps (ns, increasing) and (N, 3) float64 poses (x, y, θ)."""

    stamps_ns: np.ndarray
    poses: np.ndarray


@dataclass(frozen=True)
class GpsStream:
    """GPS fixes: (N,) int64 stamps, (N, 2) float64 (lat, lon) degrees, (N, 2, 2) east/north covariance in m²
    (NaN: unknown)."""

    stamps_ns: np.ndarray
    latlon_deg: np.ndarray
    cov_en_m2: np.ndarray


@dataclass(frozen=True)
class ReplayStreams:
    """The streams of a recording beyond its frames (None where it has none)."""

    odometry: OdometryStream | None = None
    gps: GpsStream | None = None


def read_bag_streams(path: Path | str, source: SourceConfig | None = None) -> ReplayStreams:
    """Every odometry and GPS message of a bag (the topics of `source.topics`), for `replay_log`.

    Raises:
        BagError, FileNotFoundError: as `bevpf_core.data.BagLog.open`.
    """
    from bevpf_core.data.bag_files import open_bag_reader
    from bevpf_core.data.bag_index import index_bag

    path = Path(path)
    source = source or SourceConfig()
    keep = {"odometry": source.topics.odometry, "gps": source.topics.gps}
    only = source.model_copy(update={"topics": source.topics.model_copy(
        update={role: keep.get(role) for role in type(source.topics).model_fields}
    )})
    reader = open_bag_reader(path)
    try:
        index = index_bag(reader, path, only, required=set(), strict=False)
    finally:
        reader.close()
    odometry = gps = None
    if "odometry" in index.roles:
        s = index.poses[index.roles["odometry"]]
        odometry = OdometryStream(np.asarray(s.stamps_ns, np.int64), np.asarray(s.poses, np.float64))
    if "gps" in index.roles:
        g = index.gps[index.roles["gps"]]
        gps = GpsStream(np.asarray(g.stamps_ns, np.int64), np.asarray(g.latlon, np.float64),
                        np.asarray(g.cov_en_m2, np.float64))
    return ReplayStreams(odometry, gps)


@dataclass(frozen=True)
class ReplayReport:
    """What `replay_log` sent.

    Attributes:
        frames: frames sent (RGB + depth each).
        messages, bytes_sent: everything sent (camera info, odometry, GPS, images).
        odometry_messages, gps_messages: of those.
        log_duration_s: the span of the replayed stamps.
        wall_s: seconds the replay took.
        rate_achieved: `log_duration_s / wall_s` (the requested rate when the sender keeps up).
        max_lag_s: the largest delay of a message behind its schedule (NaN for `rate = inf`: no schedule).
        encode_ms_median: median milliseconds to read and encode one frame.
        status: the server's `StatusReply` after the last message (None when not asked).
    """

    frames: int
    messages: int
    bytes_sent: int
    odometry_messages: int
    gps_messages: int
    log_duration_s: float
    wall_s: float
    rate_achieved: float
    max_lag_s: float
    encode_ms_median: float
    status: StatusReply | None

    def to_dict(self) -> dict[str, Any]:
        data = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "status"}
        data["status"] = None if self.status is None else self.status.model_dump(mode="json")
        return data


def _stamp_ns(t_s: float) -> int:
    return int(round(float(t_s) * _NS))


def replay_log(
    log: Log,
    client: IngestClient,
    rate: float = 1.0,
    progress: bool = True,
    *,
    streams: ReplayStreams | None = None,
    start: int = 0,
    stop: int | None = None,
    jpeg_quality: int = 90,
    depth_encoding: str = "png16",
    ask_status: bool = True,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> ReplayReport:
    """Replay a log as a live robot would stream it, at real time × `rate`.

    Sends the camera info (K and `T_robot_camera`) before the first frame and whenever it changes,
    then every frame's RGB (JPEG) and depth (16-bit PNG in mm, or float32) at its stamp, the
    odometry and the GPS fixes: from `streams` when they are denser than the frames there (a
    bag's own topics, `read_bag_streams`), else the frames' odometry poses and GPS fixes. Each
    message goes out at `t0_wall + (stamp − first stamp) / rate`; a sender that falls behind sends
    at once (and the lag is reported), it never skips.

    Args:
        log: any `Log`.
        client: a connected `IngestClient`.
        rate: speed factor (> 0; `math.inf`: as fast as possible).
        progress: show a tqdm bar.
        streams: denser odometry / GPS of the recording.
        start, stop: the frame range (slice semantics).
        jpeg_quality: of the RGB images.
        depth_encoding: "png16" or "float32".
        ask_status: finish with `client.status()` (all messages handled by the server).
        clock, sleep: the wall clock (seconds) and how to wait (tests pass fakes).

    Returns:
        The `ReplayReport`.

    Raises:
        ValueError: a bad rate or an empty frame range. IngestConnectionError: the link dropped.
    """
    from tqdm import tqdm

    if not rate > 0:
        raise ValueError(f"rate must be > 0 (math.inf: as fast as possible), got {rate}")
    indices = range(len(log))[start:stop]
    if len(indices) == 0:
        raise ValueError(f"frame range [{start}:{stop}] of a log of {len(log)} frames is empty")
    stamps = np.asarray(log.timestamps_s, dtype=np.float64)[list(indices)]
    t_first, t_last = _stamp_ns(stamps[0]), _stamp_ns(stamps[-1])

    # The schedule: (stamp, order at equal stamps, kind, item). Frames are read when sent.
    events: list[tuple[int, int, str, Any]] = [
        (_stamp_ns(t), 3, "frame", i) for t, i in zip(stamps, indices, strict=True)
    ]
    odom = streams.odometry if streams is not None else None
    if odom is not None:
        denser = np.count_nonzero((odom.stamps_ns >= t_first) & (odom.stamps_ns <= t_last)) > len(indices)
        inside = (odom.stamps_ns >= t_first - _NS) & (odom.stamps_ns <= t_last + _NS)  # 1 s either side
        odom = odom if denser else None
        if odom is not None:
            events += [
                (int(t), 1, "odometry", p) for t, p in zip(odom.stamps_ns[inside], odom.poses[inside], strict=True)
            ]
    gps = streams.gps if streams is not None else None
    if gps is not None:
        inside = (gps.stamps_ns >= t_first - _NS) & (gps.stamps_ns <= t_last + _NS)
        events += [
            (int(t), 2, "gps", (ll, c))
            for t, ll, c in zip(gps.stamps_ns[inside], gps.latlon_deg[inside], gps.cov_en_m2[inside], strict=True)
        ]
    events.sort(key=lambda e: (e[0], e[1]))

    encode_ms: list[float] = []
    max_lag = 0.0
    sent0, bytes0 = client.messages_sent, client.bytes_sent
    n_odom = n_gps = n_frames = 0
    camera: tuple[bytes, bytes, tuple[int, ...]] | None = None  # what the last camera_info said
    bar = tqdm(total=len(indices), desc="replay", unit="frame", disable=not progress)
    wall0 = clock()
    try:
        for t_ns, _, kind, item in events:
            frame: Frame | None = None
            rgb = depth = b""
            if kind == "frame":
                t0 = time.perf_counter()
                frame = log[item]
                rgb = codec.encode_rgb(frame.rgb, "jpeg", jpeg_quality=jpeg_quality)
                depth = codec.encode_depth(frame.depth_m, depth_encoding)
                encode_ms.append(1e3 * (time.perf_counter() - t0))
            if math.isfinite(rate):
                target = wall0 + (t_ns - events[0][0]) / _NS / rate
                now = clock()
                if target > now:
                    sleep(target - now)
                else:
                    max_lag = max(max_lag, now - target)
            if kind == "odometry":
                client.send_odometry(t_ns, *item)
                n_odom += 1
            elif kind == "gps":
                latlon, cov = item
                client.send_gps(t_ns, latlon[0], latlon[1], cov_en_m2=cov)
                n_gps += 1
            else:
                assert frame is not None
                h, w = frame.rgb.shape[:2]
                key = (np.asarray(frame.K, float).tobytes(), np.asarray(frame.T_robot_camera, float).tobytes(), (h, w))
                if key != camera:
                    camera = key
                    client.send_camera_info(t_ns, frame.K, w, h, T_robot_camera=frame.T_robot_camera)
                if odom is None:
                    client.send_odometry(t_ns, *frame.odom_pose)
                    n_odom += 1
                if gps is None and frame.gps is not None:
                    lat, lon = utm_to_latlon(frame.gps.xy_utm[0], frame.gps.xy_utm[1], frame.gps.epsg)
                    client.send_gps(t_ns, float(lat), float(lon), cov_en_m2=frame.gps.cov_xy_m2)
                    n_gps += 1
                client.send_rgb(t_ns, rgb, encoding="jpeg")
                h, w = frame.depth_m.shape
                client.send_depth(t_ns, depth, encoding=depth_encoding, width=w, height=h,
                                  scale_m_per_unit=0.001 if depth_encoding == "png16" else None)
                n_frames += 1
                bar.update(1)
    finally:
        bar.close()
    wall = clock() - wall0
    messages, bytes_sent = client.messages_sent - sent0, client.bytes_sent - bytes0
    status = client.status() if ask_status else None
    duration = (events[-1][0] - events[0][0]) / _NS
    return ReplayReport(
        frames=n_frames,
        messages=messages,
        bytes_sent=bytes_sent,
        odometry_messages=n_odom,
        gps_messages=n_gps,
        log_duration_s=duration,
        wall_s=wall,
        rate_achieved=duration / wall if wall > 0 else math.inf,
        max_lag_s=max_lag if math.isfinite(rate) else math.nan,
        encode_ms_median=statistics.median(encode_ms) if encode_ms else math.nan,
        status=status,
    )
