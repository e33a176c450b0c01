"""Fixtures of the live-source tests: a tiny generated world, frames made in memory, a loopback
uvicorn server with the ingest router mounted."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from bevpf_core.data.frame import Frame

# The generated world's camera (small preset: 96 × 72, 90° horizontal field of view).
K_SMALL = np.array([[48.0, 0.0, 47.5], [0.0, 48.0, 35.5], [0.0, 0.0, 1.0]])
# A camera 1.5 m up, looking forward: optical (z fwd, x right, y down) → robot (x fwd, y left, z up).
T_ROBOT_CAMERA = np.array(
    [[0.0, 0.0, 1.0, 0.4], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.5], [0.0, 0.0, 0.0, 1.0]]
)


def make_frame(t_s: float, odom_pose=(0.0, 0.0, 0.0), *, seed: int = 0, size=(72, 96)) -> Frame:
    """A frame with seeded random colour and a depth ramp of 2–20 m."""
    rng = np.random.default_rng(seed)
    h, w = size
    depth = np.tile(np.linspace(2.0, 20.0, h, dtype=np.float32)[:, None], (1, w))
    return Frame(
        timestamp_s=t_s,
        rgb=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        depth_m=depth,
        K=K_SMALL.copy(),
        T_robot_camera=T_ROBOT_CAMERA.copy(),
        odom_pose=np.asarray(odom_pose, dtype=np.float64),
    )


@pytest.fixture(scope="session")
def live_world(tmp_path_factory) -> Path:
    """A 140 m world with one ~22 m route: 22 frames at 2 Hz with odometry, ground truth and GPS (~5 s)."""
    from bevpf_core.data.world.generate import generate_world
    from bevpf_core.data.world.presets import WorldConfig, preset

    values = preset("small").model_dump()
    values.update(name="live_test", size_m=(140.0, 140.0))
    values["trails"].update(node_spacing_m=35.0, max_edge_m=80.0, margin_m=10.0)
    values["drive"].update(num_train=1, num_seen_test=0, num_unseen_test=0, length_m=(20.0, 25.0))
    out = tmp_path_factory.mktemp("live") / "world"
    generate_world(WorldConfig.model_validate(values), 0, out, workers=1, progress=False)
    return out


@pytest.fixture(scope="session")
def live_bag(live_world) -> Path:
    return live_world / "bags" / "route_00"


@contextlib.contextmanager
def serve(app) -> Iterator[int]:
    """Run a FastAPI app with uvicorn on a free loopback port in a thread; yields the port."""
    import uvicorn

    server = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", port=0, ws="websockets-sansio", log_level="warning", lifespan="off")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20.0
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.01)
    try:
        yield server.servers[0].sockets[0].getsockname()[1]
    finally:
        server.should_exit = True
        thread.join(timeout=10.0)


@pytest.fixture
def ingest_server():
    """A factory: `with ingest_server(sink, **router_kwargs) as url:` serves `/api/ingest` on loopback."""
    from fastapi import FastAPI

    from app.console.ingest import ingest_router

    @contextlib.contextmanager
    def start(sink, **kwargs):
        app = FastAPI()
        kwargs.setdefault("max_message_bytes", 4 << 20)
        app.include_router(ingest_router(sink, **kwargs))
        with serve(app) as port:
            yield f"ws://127.0.0.1:{port}/api/ingest"

    return start
