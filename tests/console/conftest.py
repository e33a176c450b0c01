"""Fixtures of the console tests: a small two-route world, a tiny real checkpoint, sessions on it and a
running console (viser + FastAPI on loopback).

`console_server` (module scope) is shared with the browser tests: it yields a `RunningConsole` with
`.url` (``http://127.0.0.1:<free port>``), `.session` (its `ConsoleSession`) and `.token` (None: no
authentication on loopback). Tests that need a known state start with `Reset` (and `ResetParams`).
`serve_console(session, **start_console_kwargs)` runs a console for one test (a context manager);
`wait_until(predicate)` polls.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import torch

from app.paths import config_file
from bevpf_core.config import BevpfConfig, FilterConfig, MapConfig, load_section
from bevpf_core.networks.model import seeded_model

NUM_PARTICLES = 32

CHROMIUM = Path("/usr/bin/chromium")
"""Debian's Chromium, which the browser tests drive with Playwright (no `playwright install`)."""
SCREENSHOTS = Path(__file__).resolve().parents[2] / "artifacts" / "screenshots"
BROWSER_TESTS = [
    pytest.mark.slow,
    pytest.mark.skipif(not CHROMIUM.exists(), reason=f"no Chromium at {CHROMIUM} (Debian: apt-get install chromium)"),
]
"""The marks of a browser test module (``pytestmark = BROWSER_TESTS``)."""


def poll(probe: Callable[[], object], what: str, timeout_s: float = 60.0, interval_s: float = 0.05) -> object:
    """Poll `probe` until it returns something other than None or False (0 counts); that value."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = probe()
        if value is not None and value is not False:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(interval_s)


@pytest.fixture(scope="module")
def browser():
    """Headless Chromium (module scope). No GPU here: WebGL runs on SwiftShader, which recent Chromium
    only enables when asked to."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        launched = playwright.chromium.launch(
            executable_path=str(CHROMIUM), args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
        )
        yield launched
        launched.close()


def reset_console(http, *, whatif: bool = False) -> None:
    """Bring the shared console back to a known state: paused, not initialised, the config's parameters,
    frame 0 (and no what-if run, with `whatif`)."""
    steps = [("POST", "/api/pause", None), ("POST", "/api/reset", None), ("POST", "/api/params/reset", None)]
    if whatif:
        steps.append(("DELETE", "/api/whatif", None))
    for method, path, body in [*steps, ("POST", "/api/seek", {"frame": 0})]:
        http.request(method, path, json=body).raise_for_status()


def wait_until(predicate: Callable[[], object], timeout_s: float = 60.0, what: str = "the condition") -> object:
    """Poll `predicate` every 20 ms until it returns something true; that value (AssertionError on timeout)."""
    return poll(lambda: predicate() or None, what, timeout_s, interval_s=0.02)


@contextlib.contextmanager
def serve_console(session, **kwargs) -> Iterator:
    """A running console (`start_console(session, host="127.0.0.1", port=0, **kwargs)`); stopped, and the
    session closed, afterwards."""
    from app.console.server import start_console

    running = start_console(session, host="127.0.0.1", port=0, **kwargs)
    try:
        yield running
    finally:
        running.stop()
        session.close()


def two_route_world(out: Path) -> Path:
    """A 200 m world with two ~45 m routes (about 34 frames each at 2 Hz; ground truth, GPS); returns `out`."""
    from bevpf_core.data.world.generate import generate_world
    from bevpf_core.data.world.presets import WorldConfig, preset

    values = preset("small").model_dump()
    values.update(name="console_test", size_m=(200.0, 200.0))
    values["trails"].update(node_spacing_m=40.0, max_edge_m=100.0)
    values["drive"].update(num_train=2, num_seen_test=0, num_unseen_test=0, length_m=(40.0, 50.0))
    generate_world(WorldConfig.model_validate(values), 0, out, workers=1, progress=False)
    return out


@pytest.fixture(scope="session", autouse=True)
def _one_torch_thread():
    """One torch thread for the whole console suite (the session's worker runs torch on the process's setting).

    On the 2-core test machines other work often holds a core, and two OpenMP threads then wait on
    each other (see tests/localization/conftest.py).
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def console_world(tmp_path_factory) -> Path:
    """The world folder (dataset.yaml, world.yaml, aerial.tif, bags/route_00, bags/route_01)."""
    return two_route_world(tmp_path_factory.mktemp("console") / "world")


@pytest.fixture(scope="session")
def console_checkpoint(tmp_path_factory, tiny_model_config) -> Path:
    """A weights checkpoint of the tiny network (seeded random weights), in the format `load_checkpoint` reads."""
    from bevpf_core.training.checkpoint import CHECKPOINT_FORMAT

    net = seeded_model(tiny_model_config())
    path = tmp_path_factory.mktemp("console_model") / "tiny.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "kind": "weights", "model_config": net.config.model_dump(mode="json"),
                "model": net.state_dict()}, path)
    return path


@pytest.fixture(scope="session")
def console_config(console_world) -> BevpfConfig:
    """The shipped filter defaults with N = 32 particles, on the world's map."""
    filter_config = load_section(config_file("filter"), FilterConfig).model_copy(
        update={"num_particles": NUM_PARTICLES}
    )
    return BevpfConfig(filter=filter_config, map=MapConfig(path=console_world / "aerial.tif"))


@pytest.fixture
def make_session(console_config, console_world, console_checkpoint):
    """A factory of `ConsoleSession`s on route_00 (keyword arguments as `ConsoleSession.open`, and `config`
    instead of `console_config`); closed after the test."""
    from app.console.session import ConsoleSession

    sessions = []

    def make(config=console_config, **kwargs):
        kwargs.setdefault("data_root", console_world / "bags")
        session = ConsoleSession.open(config, console_world / "bags" / "route_00", console_checkpoint, **kwargs)
        sessions.append(session)
        return session

    yield make
    for session in sessions:
        session.close()


@pytest.fixture(scope="module")
def console_server(console_config, console_world, console_checkpoint):
    """A running console on 127.0.0.1 (free port) for route_00 of the test world, with data root `bags/`."""
    from app.console.server import start_console
    from app.console.session import ConsoleSession

    session = ConsoleSession.open(console_config, console_world / "bags" / "route_00", console_checkpoint,
                                  data_root=console_world / "bags")
    running = start_console(session, host="127.0.0.1", port=0)
    yield running
    running.stop()
    session.close()


@pytest.fixture
def make_live_session(console_config, console_checkpoint):
    """A factory of live `ConsoleSession`s on the test world's map (keyword arguments as `ConsoleSession.open`,
    and `config`)."""
    from app.console.session import ConsoleSession

    sessions = []

    def make(config=console_config, **kwargs):
        session = ConsoleSession.open(config, None, console_checkpoint, live=True, **kwargs)
        sessions.append(session)
        return session

    yield make
    for session in sessions:
        session.close()


def feed_frame(assembler, frame, *, t_offset_s: float = 0.0) -> None:
    """Hand one frame to a live session's assembler as the robot would stream it (camera info, odometry,
    GPS, JPEG RGB, 16-bit PNG depth); every message must be accepted or pending."""
    from bevpf_core.geo.utm import utm_to_latlon
    from bevpf_core.live import IngestMessage, codec
    from bevpf_core.live.schema import CameraInfoHeader, DepthHeader, GpsHeader, OdometryHeader, RgbHeader

    t = round((frame.timestamp_s + t_offset_s) * 1e9)
    h, w = frame.rgb.shape[:2]
    messages = [
        IngestMessage(CameraInfoHeader(stamp_ns=t, width=w, height=h, K=frame.K.tolist(),
                                       T_robot_camera=frame.T_robot_camera.tolist())),
        IngestMessage(OdometryHeader(stamp_ns=t, x=frame.odom_pose[0], y=frame.odom_pose[1], yaw=frame.odom_pose[2])),
    ]
    if frame.gps is not None:
        lat, lon = utm_to_latlon(frame.gps.xy_utm[0], frame.gps.xy_utm[1], frame.gps.epsg)
        messages.append(IngestMessage(GpsHeader(stamp_ns=t, latitude_deg=float(lat), longitude_deg=float(lon),
                                                cov_en_m2=frame.gps.cov_xy_m2.tolist())))
    messages += [
        IngestMessage(RgbHeader(stamp_ns=t, encoding="jpeg"), codec.encode_rgb(frame.rgb, "jpeg")),
        IngestMessage(DepthHeader(stamp_ns=t, encoding="png16", scale_m_per_unit=0.001),
                      codec.encode_depth(frame.depth_m, "png16")),
    ]
    for message in messages:
        outcome = assembler.submit(message)
        assert outcome.status != "rejected", outcome
