"""Measure a running console as its browsers meet it: raw websocket clients, a headless Chromium, the traffic.

This is the measurement harness of the console's flow control (`app.console.bandwidth` holds the
flow control itself). It lives in the installed package, outside `app.console`, because an installed
command uses it: `bevpf bench --map-km2` (`app.scale_bench`) loads the page with `page_load` and plays
the log with `keep_playing`; the console's tests use the raw clients. The console never imports it.

- `ViserReader`, `StateStreamReader`: raw clients of the map view's websocket (viser's own wire
  format, `decode_viser_frame` / `encode_viser_message`; it answers the lag probes like a browser
  and mirrors the scene) and of the state stream (``/api/stream``, acknowledging each state), each on
  its own thread, optionally reading one message every `read_interval_s` (a slow reader).
- `page_load`: a headless Chromium (Playwright, Debian's package) on the console's page, with the bytes
  it received while loading, per channel (`CHANNELS`: websocket frames and HTTP bodies).
- `keep_playing`: keep the console playing (initialised at the ground truth, looping at the end).
- `run_experiment` (``python -m app.console_probe --url http://127.0.0.1:8080 --seconds 30``): the
  page's traffic per channel while the console plays; then two throttled raw readers (one message a
  second, one on the map view's websocket, one on the state stream) join, and the report shows whether
  what they read is the newest state (`staleness_s`), and whether the normal client's rates and the
  filter's achieved rate moved.

Playwright and Chromium are test / developer tools (``pip install '.[test]'``); they are imported
only when a page is measured, with an install hint.

Convention:
    Times are `time.monotonic()` seconds (real time: these measure a real console); rates per second;
    sizes in bytes (KB = 1000 bytes). Websocket sizes are payload bytes (after any permessage-deflate),
    an upper bound of what the link carries for them; HTTP sizes are body + headers as Chromium
    reports them.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import statistics
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.console.bandwidth import VERSION_MARKER

__all__ = [
    "CHANNELS",
    "CHROMIUM",
    "ChannelTraffic",
    "ExperimentReport",
    "PageTraffic",
    "Received",
    "StateStreamReader",
    "ViserReader",
    "decode_viser_frame",
    "encode_viser_message",
    "keep_playing",
    "main",
    "page_load",
    "run_experiment",
    "staleness_s",
]

CHROMIUM = Path("/usr/bin/chromium")
"""The browser the measurement drives (Debian's package)."""


# ------------------------------------------------------------------------------------------ raw clients


def decode_viser_frame(data: bytes) -> list[dict[str, Any]]:
    """The messages of one websocket frame viser 1.1.1 sends to its client.

    The wire format (`viser.infra._infra._message_producer`): 8 bytes uncompressed size, 8 bytes
    compressed size (little-endian), a zstd-compressed msgpack ``{"messages": [...],
    "binaryBufferLengths": [...]}``, then the raw numpy buffers, each 8-byte aligned; a message holds
    ``{"__binary_index": i, "dtype": ...}`` where buffer i goes.

    Returns:
        The messages as dicts (``"type"`` is the message class), arrays as flat numpy arrays.

    Raises:
        ValueError: `data` is not such a frame.
    """
    import msgspec
    import zstandard

    if len(data) < 16:
        raise ValueError(f"a viser frame has a 16-byte header, got {len(data)} bytes")
    size = int.from_bytes(data[:8], "little")
    compressed = int.from_bytes(data[8:16], "little")
    if 16 + compressed > len(data):
        raise ValueError(f"a viser frame of {len(data)} bytes cannot hold {compressed} compressed bytes")
    payload = msgspec.msgpack.decode(zstandard.ZstdDecompressor().decompress(data[16 : 16 + compressed], size))
    buffers: list[np.ndarray] = []
    offset = 16 + compressed
    for length in payload.get("binaryBufferLengths", ()):
        offset += (8 - offset % 8) % 8
        buffers.append(np.frombuffer(data, dtype=np.uint8, count=length, offset=offset))
        offset += length

    def restore(value: Any) -> Any:
        if isinstance(value, dict):
            if "__binary_index" in value and "dtype" in value:
                return buffers[value["__binary_index"]].view(np.dtype(value["dtype"]))
            return {k: restore(v) for k, v in value.items()}
        if isinstance(value, list):
            return [restore(v) for v in value]
        return value

    return [restore(message) for message in payload["messages"]]


def encode_viser_message(message: dict[str, Any]) -> bytes:
    """One client → server viser message (a dict with ``"type"``, the message class) as its wire bytes (msgpack)."""
    import msgspec

    if "type" not in message:
        raise ValueError(f"a viser message needs a 'type', got keys {sorted(message)}")
    return msgspec.msgpack.encode(message)


@dataclass(frozen=True)
class Received:
    """One message a raw reader read.

    Attributes:
        t_s: when the reader took it (monotonic s). nbytes: its payload size.
        version: the session state version it carries (None: not a state message).
        frame_index: that state's frame (None: uninitialised or unknown).
        achieved_rate_hz: the filter's achieved rate in that state (state stream only).
        nodes: the scene nodes the message created or changed (map view only).
    """

    t_s: float
    nbytes: int
    version: int | None = None
    frame_index: int | None = None
    achieved_rate_hz: float | None = None
    nodes: frozenset[str] = frozenset()


class _Reader:
    """A websocket client on its own thread that reads one message every `read_interval_s`."""

    def __init__(self, url: str, *, read_interval_s: float = 0.0, subprotocols: Sequence[str] | None = None) -> None:
        if not read_interval_s >= 0:
            raise ValueError(f"read_interval_s must be ≥ 0, got {read_interval_s}")
        self.url = url
        self.read_interval_s = float(read_interval_s)
        self._subprotocols = list(subprotocols) if subprotocols else None
        self.received: list[Received] = []
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._open = threading.Event()
        self._connected = False
        self._thread = threading.Thread(target=self._run, name=f"reader {url}", daemon=True)

    def start(self, timeout_s: float = 15.0) -> _Reader:
        """Connect (waits until the websocket is open) and start reading."""
        self._thread.start()
        if not self._open.wait(timeout_s) or not self._connected:
            self.stop()
            raise ConnectionError(f"could not open the websocket {self.url} in {timeout_s:g} s: {self.error}")
        return self

    def stop(self) -> None:
        """Close the websocket and stop the thread."""
        self._stop.set()
        self._thread.join(timeout=10.0)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        from websockets.exceptions import ConnectionClosed
        from websockets.sync.client import connect

        try:
            with connect(self.url, subprotocols=self._subprotocols, max_size=64 * 2**20, compression=None,
                         open_timeout=10) as ws:
                self._on_open(ws)
                self._connected = True
                self._open.set()
                while not self._stop.is_set():
                    try:
                        data = ws.recv(timeout=0.2)
                    except TimeoutError:
                        continue
                    except ConnectionClosed:
                        return
                    self._handle(ws, data, time.monotonic())
                    if self.read_interval_s:
                        self._stop.wait(self.read_interval_s)
        except Exception as exc:  # reported through `error` (and by `start` when it never opened)
            self.error = exc
        finally:
            self._open.set()

    def _on_open(self, ws: Any) -> None:
        """Say what the client says first (the subclasses; nothing by default)."""

    def _handle(self, ws: Any, data: bytes | str, t_s: float) -> None:
        """Take one message (the subclasses)."""
        raise NotImplementedError


class StateStreamReader(_Reader):
    """A raw client of ``/api/stream`` (the state JSON), acknowledging each state it reads.

    Args:
        url: the console's ``http://host:port`` (or the websocket URL itself).
        read_interval_s: pause after each message read (1.0: a reader taking one message a second).
        ack: send ``{"ack": <version>}`` after each state (and ask for flow control with ``?ack=1``).
        max_rate_hz: ask the server for at most this many states a second (``?max_rate_hz=``), or None.
    """

    def __init__(self, url: str, *, read_interval_s: float = 0.0, ack: bool = True,
                 max_rate_hz: float | None = None) -> None:
        query = [*(["ack=1"] if ack else []), *([f"max_rate_hz={max_rate_hz:g}"] if max_rate_hz else [])]
        base = url if url.startswith("ws") else _ws_url(url, "/api/stream")
        super().__init__(base + ("?" + "&".join(query) if query else ""), read_interval_s=read_interval_s)
        self.ack = ack

    def _handle(self, ws: Any, data: bytes | str, t_s: float) -> None:
        text = data.decode() if isinstance(data, bytes) else data
        state = json.loads(text)
        self.received.append(Received(t_s, len(text.encode()), state.get("version"), state.get("frame_index"),
                                      state.get("achieved_rate_hz")))
        if self.ack:
            ws.send(json.dumps({"ack": state.get("version")}))


class ViserReader(_Reader):
    """A raw client of the map view's websocket that behaves like a (slow) browser on the wire.

    It answers the map view's lag probes (localStorage reads) when it reads them, as the browser does
    once it has handled the messages before them, and it mirrors the scene: `nodes` holds the
    properties each scene node has after the messages read so far (what a browser would draw).

    Args:
        url: the console's ``http://host:port`` (connects to ``/viser``), or a viser server's own
            ``ws://`` / ``http://127.0.0.1:<port>`` when `direct`.
        read_interval_s: pause after each frame read.
        answer_probes: answer the lag probes (False: a client that never answers).
        direct: `url` is the viser server itself (no ``/viser`` prefix).

    Attributes:
        nodes: scene node name → its properties (arrays flat), plus ``"visible"``.
        gui: GUI element uuid → its properties.
        probes_answered: lag probes answered.
    """

    def __init__(self, url: str, *, read_interval_s: float = 0.0, answer_probes: bool = True,
                 direct: bool = False) -> None:
        import viser

        target = url if url.startswith("ws") else _ws_url(url, "" if direct else "/viser")
        super().__init__(target, read_interval_s=read_interval_s, subprotocols=[f"viser-v{viser.__version__}"])
        self.answer_probes = answer_probes
        self.nodes: dict[str, dict[str, Any]] = {}
        self.gui: dict[str, dict[str, Any]] = {}
        self.probes_answered = 0
        self._lock = threading.Lock()

    def _on_open(self, ws: Any) -> None:
        # viser counts a client as connected once it reports its camera: a 1280 × 720 view straight
        # down from 300 m (OpenCV axes: x east, y south, z down).
        ws.send(encode_viser_message({
            "type": "ViewerCameraMessage", "wxyz": (0.0, 1.0, 0.0, 0.0), "position": (0.0, 0.0, 300.0),
            "fov": 1.0, "near": 1.0, "far": 1e4, "image_height": 720, "image_width": 1280,
            "look_at": (0.0, 0.0, 0.0), "up_direction": (0.0, 0.0, 1.0),
        }))

    def node(self, name: str) -> dict[str, Any] | None:
        """A copy of a scene node's properties (None: no such node)."""
        with self._lock:
            props = self.nodes.get(name)
            return None if props is None else dict(props)

    def node_names(self) -> list[str]:
        """The scene nodes the client has."""
        with self._lock:
            return sorted(self.nodes)

    def _handle(self, ws: Any, data: bytes | str, t_s: float) -> None:
        messages = decode_viser_frame(data if isinstance(data, bytes) else data.encode())
        version = frame = None
        touched: set[str] = set()
        with self._lock:
            for m in messages:
                kind = m.get("type", "")
                if isinstance(m.get("name"), str):
                    touched.add(m["name"])
                if kind == "LocalStorageGetItemRequestMessage" and self.answer_probes:
                    ws.send(encode_viser_message({"type": "LocalStorageGetItemResponseMessage", "value": None,
                                                  "error": None, "request_uuid": m["request_uuid"]}))
                    self.probes_answered += 1
                elif kind == "SceneNodeUpdateMessage" and m["name"] in self.nodes:
                    self.nodes[m["name"]].update(m["updates"])
                elif kind == "SetSceneNodeVisibilityMessage" and m["name"] in self.nodes:
                    self.nodes[m["name"]]["visible"] = m["visible"]
                elif kind == "RemoveSceneNodeMessage":
                    for name in [n for n in self.nodes if n == m["name"] or n.startswith(m["name"] + "/")]:
                        del self.nodes[name]
                elif kind.endswith("Message") and "name" in m and isinstance(m.get("props"), dict):
                    self.nodes[m["name"]] = {**m["props"], "visible": m.get("visible", True)}
                elif kind == "GuiUpdateMessage":
                    self.gui.setdefault(m["uuid"], {}).update(m["updates"])
                elif kind.startswith("Gui") and "uuid" in m and isinstance(m.get("props"), dict):
                    self.gui[m["uuid"]] = dict(m["props"])
                content = _gui_content(m)
                marker = VERSION_MARKER.search(content) if content else None
                if marker:
                    version, frame = int(marker.group(1)), int(marker.group(2)) if marker.group(2) else None
        self.received.append(Received(t_s, len(data), version, frame, nodes=frozenset(touched)))


def _gui_content(message: dict[str, Any]) -> str | None:
    for props in (message.get("updates"), message.get("props")):
        if isinstance(props, dict) and isinstance(props.get("content"), str):
            return props["content"]
    return None


def _ws_url(http_url: str, path: str) -> str:
    base = http_url.rstrip("/")
    if base.startswith("https://"):
        return "wss://" + base.removeprefix("https://") + path
    return "ws://" + base.removeprefix("http://") + path


def staleness_s(read: Sequence[Received], reference: Sequence[Received]) -> list[float]:
    """How long each state a reader read had been out of date when it read it.

    Args:
        read: the reader's states (with versions), in the order read.
        reference: the states a fast reader received at the same time, in order (when each version
            appeared).

    Returns:
        One value per state of `read` with a version: read time − the time the next newer version
        appeared (0 when none newer had appeared yet: the state read was the newest), s.
    """
    appeared = [(r.t_s, r.version) for r in reference if r.version is not None]
    out = []
    for r in read:
        if r.version is None:
            continue
        newer = [t for t, v in appeared if v > r.version and t <= r.t_s]
        out.append(max(r.t_s - min(newer), 0.0) if newer else 0.0)
    return out


# ------------------------------------------------------------------------------------------ the page


@dataclass
class ChannelTraffic:
    """Bytes and messages (websocket frames or HTTP responses) a channel received."""

    bytes: int = 0
    messages: int = 0


CHANNELS = ("map", "state", "panels", "plots", "api", "page")
"""Channels of the page's traffic: the map view's websocket, the state stream, the panel images,
/api/history (the plots), other /api requests, and the page's own files (HTML, scripts, viser's client)."""


@dataclass
class PageTraffic:
    """What one browser received over `seconds`, per channel (`CHANNELS`)."""

    seconds: float
    channels: dict[str, ChannelTraffic] = field(default_factory=lambda: {c: ChannelTraffic() for c in CHANNELS})

    def rate(self, channel: str) -> tuple[float, float]:
        """(KB/s, messages/s) of a channel."""
        c = self.channels[channel]
        return c.bytes / 1000.0 / self.seconds, c.messages / self.seconds

    @property
    def total_kb_s(self) -> float:
        return sum(c.bytes for c in self.channels.values()) / 1000.0 / self.seconds


def _channel(url: str) -> str:
    from urllib.parse import urlparse

    path = urlparse(url).path
    if path.startswith("/viser") and urlparse(url).scheme.startswith("ws"):
        return "map"
    if path.startswith("/api/stream"):
        return "state"
    if path.startswith("/api/panels/"):
        return "panels"
    if path.startswith("/api/history"):
        return "plots"
    if path.startswith("/api/"):
        return "api"
    return "page"


class _PageCounter:
    """Counts a Playwright page's received bytes per channel while `counting` is set."""

    def __init__(self, page: Any) -> None:
        self.counting: PageTraffic | None = None
        self._finished: list[tuple[PageTraffic, Any]] = []
        page.on("websocket", self._on_websocket)
        page.on("requestfinished", self._on_request)

    def _on_websocket(self, ws: Any) -> None:
        channel = _channel(ws.url)

        def received(payload: str | bytes) -> None:
            if self.counting is not None:
                c = self.counting.channels[channel]
                c.bytes += len(payload.encode() if isinstance(payload, str) else payload)
                c.messages += 1

        ws.on("framereceived", received)

    def _on_request(self, request: Any) -> None:
        if self.counting is not None:
            self._finished.append((self.counting, request))

    def settle(self) -> None:
        """Add the sizes of the HTTP responses finished so far (asks the browser for them)."""
        for traffic, request in self._finished:
            try:
                sizes = request.sizes()
            except Exception:  # the page navigated away or closed: the size is gone
                continue
            c = traffic.channels[_channel(request.url)]
            c.bytes += int(sizes.get("responseBodySize", 0)) + int(sizes.get("responseHeadersSize", 0))
            c.messages += 1
        self._finished.clear()


@contextlib.contextmanager
def _browser_page(
    url: str, *, chromium: Path, viewport: dict[str, int], warmup_s: float
) -> Iterator[tuple[Any, _PageCounter, PageTraffic]]:
    """A headless Chromium on the console's page, loaded and `warmup_s` settled; with its counter and
    what it received while loading (from the first request)."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise RuntimeError("measuring a page needs Playwright: pip install '.[test]' (and Chromium)") from None
    if not chromium.exists():
        raise FileNotFoundError(f"no Chromium at {chromium} (Debian: apt-get install chromium)")
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(
            executable_path=str(chromium), args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
        )
        try:
            page = browser.new_context(viewport=viewport).new_page()
            counter = _PageCounter(page)
            initial = PageTraffic(seconds=0.0)
            counter.counting = initial
            start = time.monotonic()
            page.goto(url.rstrip("/") + "/")
            page.frame_locator("#map").locator("canvas").first.wait_for(timeout=60_000)
            page.wait_for_timeout(warmup_s * 1000.0)
            counter.counting = None
            counter.settle()
            initial.seconds = time.monotonic() - start
            yield page, counter, initial
        finally:
            browser.close()


@contextlib.contextmanager
def page_load(
    url: str, *, chromium: Path = CHROMIUM, viewport: dict[str, int] | None = None, warmup_s: float = 6.0
) -> Iterator[tuple[Any, PageTraffic]]:
    """A headless Chromium on the console's page, with what it received while loading (`_browser_page`)."""
    view = viewport or {"width": 1600, "height": 1000}
    with _browser_page(url, chromium=chromium, viewport=view, warmup_s=warmup_s) as (page, _, initial):
        yield page, initial


def _measure_page(page: Any, counter: _PageCounter, seconds: float) -> PageTraffic:
    """Count what an open page receives over `seconds` (the page keeps running meanwhile)."""
    traffic = PageTraffic(seconds=float(seconds))
    counter.counting = traffic
    page.wait_for_timeout(seconds * 1000.0)  # Playwright delivers the page's events while it waits
    counter.counting = None
    counter.settle()
    return traffic


# ------------------------------------------------------------------------------------------ the experiment


@contextlib.contextmanager
def keep_playing(url: str, *, speed: float = 1.0, poll_s: float = 0.5) -> Iterator[None]:
    """Keep the console playing while inside: initialise at the ground truth if it is not, play at
    `speed`, and start again from the earliest frame at the end of the log; pause on exit.

    Raises:
        RuntimeError: the console is not initialised and its frame has no ground truth to start at.
    """
    import httpx

    stop = threading.Event()
    with httpx.Client(base_url=url, timeout=60.0) as http:
        state = http.get("/api/state").raise_for_status().json()
        if state["estimate"] is None:
            if state["gt"] is None:
                raise RuntimeError(f"{url}: the console is not initialised and frame {state['cursor_frame']} "
                                   "has no ground truth to initialise at")
            http.post("/api/init", json=state["gt"]).raise_for_status()
        http.post("/api/speed", json={"factor": speed}).raise_for_status()
        http.post("/api/play").raise_for_status()

        def loop() -> None:
            with httpx.Client(base_url=url, timeout=60.0) as h:
                while not stop.wait(poll_s):
                    s = h.get("/api/state").json()
                    if s["status"] == "at_end":
                        h.post("/api/seek", json={"frame": s["earliest_frame"] or 0})
                        h.post("/api/play")

        thread = threading.Thread(target=loop, name="keep-playing", daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join(timeout=10.0)
            http.post("/api/pause")


@dataclass
class ExperimentReport:
    """The figures of `run_experiment`.

    Attributes:
        initial: what the page received while it loaded (until `warmup_s` after its map view appeared).
        baseline: the page's traffic at the default settings while playing at `speed`.
        before_slow, with_slow: the page's traffic at `slow_speed`, without and then with the two slow readers.
        filter_rate_hz: mean `achieved_rate_hz` of the states (before_slow, with_slow).
        slow_map, slow_state: what the slow readers read (`Received`).
        map_staleness_s, state_staleness_s: `staleness_s` of each state they read.
        speed, slow_speed: the playback speeds of the two parts.
    """

    initial: PageTraffic
    baseline: PageTraffic
    before_slow: PageTraffic
    with_slow: PageTraffic
    filter_rate_hz: tuple[float, float]
    slow_map: list[Received]
    slow_state: list[Received]
    map_staleness_s: list[float]
    state_staleness_s: list[float]
    speed: float
    slow_speed: float

    def format(self) -> str:
        """A plain-text report."""
        initial_mb = sum(c.bytes for c in self.initial.channels.values()) / 1e6
        lines = [f"initial load ({self.initial.seconds:.0f} s, paused): {initial_mb:.2f} MB (the page, viser's client, "
                 "the orthophoto tiles, the first panels)",
                 f"per client at the default settings, playing at {self.speed:g}x, over {self.baseline.seconds:g} s:",
                 f"  {'channel':<8} {'KB/s':>8} {'msg/s':>7}"]
        for channel in CHANNELS:
            kb, n = self.baseline.rate(channel)
            lines.append(f"  {channel:<8} {kb:8.1f} {n:7.2f}")
        lines.append(f"  {'total':<8} {self.baseline.total_kb_s:8.1f}")
        lines.append(f"at {self.slow_speed:g}x, over {self.with_slow.seconds:g} s each: without / with two slow "
                     "readers (one message a second: one on the map view, one on /api/stream)")
        for channel in ("map", "state", "panels"):
            (kb, n), (kb2, n2) = self.before_slow.rate(channel), self.with_slow.rate(channel)
            lines.append(f"  normal client {channel:<7} {n:6.2f} → {n2:6.2f} messages/s   {kb:7.1f} → {kb2:7.1f} KB/s")
        lines.append(f"  filter achieved rate   {self.filter_rate_hz[0]:6.2f} → {self.filter_rate_hz[1]:6.2f} Hz")
        for name, read, stale in (("map view", self.slow_map, self.map_staleness_s),
                                  ("state stream", self.slow_state, self.state_staleness_s)):
            states = [r for r in read if r.version is not None]
            if not stale:
                lines.append(f"  slow {name} reader: {len(read)} messages read, none carried a state")
                continue
            lines.append(f"  slow {name} reader: {len(read)} messages, {len(states)} states; out of date when read by "
                         f"median {statistics.median(stale):.2f} s, max {max(stale):.2f} s; the last (version "
                         f"{states[-1].version}) by {stale[-1]:.2f} s")
        return "\n".join(lines)


def _mean_rate(states: Sequence[Received], start: float, end: float) -> float:
    rates = [r.achieved_rate_hz for r in states if start <= r.t_s <= end and r.achieved_rate_hz]
    return float(np.mean(rates)) if rates else math.nan


def run_experiment(
    url: str,
    *,
    seconds: float = 30.0,
    slow_seconds: float = 15.0,
    speed: float = 1.0,
    slow_speed: float = 100.0,
    warmup_s: float = 6.0,
    slow_interval_s: float = 1.0,
    chromium: Path = CHROMIUM,
    viewport: dict[str, int] | None = None,
    on_phase: Callable[[str], None] | None = None,
) -> ExperimentReport:
    """Measure a running console with a headless Chromium on its page, while it plays.

    Part one: the page's traffic per channel at the default settings, playing at `speed`. Part two,
    at `slow_speed` (as fast as the filter goes, by default, so that its achieved rate shows any CPU
    the slow readers cost): `slow_seconds` without, then `slow_seconds` with two slow readers.

    Args:
        url: the console, ``http://host:port``.
        seconds: part one's measurement, s.
        slow_seconds: each measurement of part two, s.
        speed, slow_speed: playback speeds of the two parts.
        warmup_s: the page loads and settles this long before counting.
        slow_interval_s: the slow readers read one message every this many seconds.
        chromium: the browser executable.
        viewport: the page's size (default 1600 × 1000).
        on_phase: called with a short description as each phase starts (progress).

    Returns:
        The `ExperimentReport`.
    """
    say = on_phase or (lambda _: None)
    say(f"page loading (+ {warmup_s:g} s)")
    view = viewport or {"width": 1600, "height": 1000}
    with _browser_page(url, chromium=chromium, viewport=view, warmup_s=warmup_s) as (page, counter, initial):
        with StateStreamReader(url) as reference:
            with keep_playing(url, speed=speed):
                page.wait_for_timeout(1000)  # playback under way
                say(f"bandwidth at {speed:g}x ({seconds:g} s)")
                baseline = _measure_page(page, counter, seconds)
            with keep_playing(url, speed=slow_speed):
                say(f"at {slow_speed:g}x without slow readers ({slow_seconds:g} s)")
                page.wait_for_timeout(1000)  # the new speed settles
                t0 = time.monotonic()
                before_slow = _measure_page(page, counter, slow_seconds)
                t1 = time.monotonic()
                say(f"at {slow_speed:g}x with two slow readers ({slow_seconds:g} s)")
                with ViserReader(url, read_interval_s=slow_interval_s) as slow_map, \
                        StateStreamReader(url, read_interval_s=slow_interval_s) as slow_state:
                    t2 = time.monotonic()
                    with_slow = _measure_page(page, counter, slow_seconds)
                    t3 = time.monotonic()
            reference_states = list(reference.received)
    return ExperimentReport(
        initial=initial,
        baseline=baseline,
        before_slow=before_slow,
        with_slow=with_slow,
        filter_rate_hz=(_mean_rate(reference_states, t0, t1), _mean_rate(reference_states, t2, t3)),
        slow_map=list(slow_map.received),
        slow_state=list(slow_state.received),
        map_staleness_s=staleness_s(slow_map.received, reference_states),
        state_staleness_s=staleness_s(slow_state.received, reference_states),
        speed=speed,
        slow_speed=slow_speed,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m app.console_probe``: measure a running console's traffic per browser (module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m app.console_probe", description=main.__doc__)
    parser.add_argument("--url", default="http://127.0.0.1:8080", help="the console (default: %(default)s)")
    parser.add_argument("--seconds", type=float, default=30.0,
                        help="the bandwidth measurement at --speed, s (default: %(default)s)")
    parser.add_argument("--speed", type=float, default=1.0, help="playback speed of it (default: %(default)s)")
    parser.add_argument("--slow-seconds", type=float, default=15.0,
                        help="each measurement without / with the slow readers, s (default: %(default)s)")
    parser.add_argument("--slow-speed", type=float, default=100.0,
                        help="playback speed of those (default: %(default)s, as fast as the filter goes)")
    parser.add_argument("--chromium", type=Path, default=CHROMIUM, help="browser executable (default: %(default)s)")
    args = parser.parse_args(argv)
    print(f"bevpf console bandwidth: {args.url}, load average {', '.join(f'{v:.2f}' for v in os.getloadavg())}",
          flush=True)
    report = run_experiment(args.url, seconds=args.seconds, speed=args.speed, slow_seconds=args.slow_seconds,
                            slow_speed=args.slow_speed, chromium=args.chromium,
                            on_phase=lambda text: print(f"  … {text}", flush=True))
    print(report.format())
    print(f"load average {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
