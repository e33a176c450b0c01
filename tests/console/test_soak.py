"""Soak test on loopback: a robot streaming RGB-D, odometry and GPS at 10 Hz into a live console (with its
journal) while 10 browsers watch the state stream and one client polls the estimate over REST.

It runs `BEVPF_SOAK_S` seconds (default 15; the figures quoted in the docs are from 60) and prints the
figures: the filter's rate in each third of the run (held: the last third within 30 % of the first),
frames assembled / processed / dropped, the filter's time per frame, each watcher's message rate and
longest gap, the latency from the robot sending a frame to a browser receiving its estimate, REST
latency, and the process's memory.

    BEVPF_SOAK_S=60 .venv/bin/pytest tests/console/test_soak.py -s
"""

from __future__ import annotations

import asyncio
import json
import os
import statistics
import threading
import time

import httpx
import numpy as np
import pytest
import websockets

from app.console.auth import AccessPolicy
from bevpf_core.data import open_log
from bevpf_core.geo.utm import utm_to_latlon
from bevpf_core.live import IngestClient

from .conftest import serve_console, wait_until

SOAK_S = float(os.environ.get("BEVPF_SOAK_S", "15"))
RATE_HZ = 10.0
WATCHERS = 10
TOKEN = "soak-test-operator-token-0123456789"

pytestmark = pytest.mark.slow


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class Robot(threading.Thread):
    """Streams a bag's frames at `RATE_HZ`, forth and back along the route (the odometry stays continuous),
    with GPS at 1 Hz; stamps advance by 1 / RATE_HZ per frame."""

    def __init__(self, url: str, log, duration_s: float) -> None:
        super().__init__(name="soak-robot", daemon=True)
        self.url, self.duration_s = url, duration_s
        self.frames = [log[i] for i in range(len(log))]
        self.sent = 0
        self.sent_at: dict[float, float] = {}  # frame stamp (s) → wall clock when its last message went out
        self.late_s: list[float] = []
        self.error: BaseException | None = None
        self.status = None

    def run(self) -> None:
        try:
            with IngestClient(self.url, token=TOKEN) as client:
                n = len(self.frames)
                cycle = list(range(n)) + list(range(n - 2, 0, -1))
                t0_stamp = self.frames[0].timestamp_s
                start = time.monotonic()
                k = 0
                while time.monotonic() - start < self.duration_s:
                    due = start + k / RATE_HZ
                    now = time.monotonic()
                    if due > now:
                        time.sleep(due - now)
                    else:
                        self.late_s.append(now - due)
                    frame = self.frames[cycle[k % len(cycle)]]
                    t = round((t0_stamp + k / RATE_HZ) * 1e9)
                    h, w = frame.rgb.shape[:2]
                    if k == 0:
                        client.send_camera_info(t, frame.K, w, h, T_robot_camera=frame.T_robot_camera)
                    client.send_odometry(t, *frame.odom_pose)
                    if k % round(RATE_HZ) == 0 and frame.gps is not None:
                        lat, lon = utm_to_latlon(frame.gps.xy_utm[0], frame.gps.xy_utm[1], frame.gps.epsg)
                        client.send_gps(t, float(lat), float(lon), cov_en_m2=frame.gps.cov_xy_m2)
                    client.send_rgb(t, frame.rgb)
                    client.send_depth(t, frame.depth_m)
                    self.sent_at[round(t / 1e9, 6)] = time.monotonic()
                    self.sent += 1
                    k += 1
                self.status = client.status()
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc


def test_ten_watchers_and_a_10hz_robot_for_a_while(make_live_session, console_world, tmp_path):
    log = open_log(console_world / "bags" / "route_00")
    session = make_live_session(journal_dir=tmp_path / "journal")
    rss0 = rss_mib()
    with serve_console(session, policy=AccessPolicy(token=TOKEN)) as running:
        base = running.url.replace("http://", "ws://")
        robot = Robot(base + "/api/ingest", log, SOAK_S + 2.0)
        watched: list[dict] = [{"times": [], "versions": [], "lags": []} for _ in range(WATCHERS)]
        stop = threading.Event()

        async def watch(record: dict) -> None:
            async with websockets.connect(base + "/api/stream", max_size=None) as ws:
                while not stop.is_set():
                    try:
                        state = json.loads(await asyncio.wait_for(ws.recv(), 0.5))
                    except TimeoutError:
                        continue
                    now = time.monotonic()
                    record["times"].append(now)
                    record["versions"].append(state["version"])
                    sent = robot.sent_at.get(round(state["timestamp_s"] or 0.0, 6))
                    if state["frame_index"] is not None and sent is not None and state["status"] == "playing":
                        record["lags"].append(now - sent)  # the robot's frame → the estimate in a browser

        async def all_watchers() -> None:
            await asyncio.gather(*(watch(r) for r in watched))

        watchers = threading.Thread(target=asyncio.run, args=(all_watchers(),), daemon=True)
        watchers.start()
        robot.start()
        with httpx.Client(base_url=running.url, timeout=30.0) as http:
            wait_until(lambda: session.snapshot().num_frames >= 1, 30, "the first live frame")
            gt = log[0].gt_pose_utm
            init = http.post("/api/init", json={"x": gt[0], "y": gt[1], "theta": gt[2]},
                             headers={"Authorization": f"Bearer {TOKEN}"})
            assert init.status_code == 200, init.text
            t_start = time.monotonic()
            processed: list[tuple[float, int]] = []
            rest_ms: list[float] = []
            filter_ms: list[float] = []
            while time.monotonic() - t_start < SOAK_S:
                t0 = time.perf_counter()
                estimate = http.get("/api/estimate")
                rest_ms.append(1e3 * (time.perf_counter() - t0))
                assert estimate.status_code == 200
                now = session.snapshot()
                processed.append((time.monotonic(), len(now.history)))
                if now.result is not None:
                    filter_ms.append(1e3 * now.result.timings_s["total"])
                time.sleep(0.5)
            t_end = time.monotonic()
        robot.join(30)
        stop.set()
        watchers.join(30)
        snap = session.snapshot()
        rss1 = rss_mib()
        kept_mib = session.history_nbytes() / 2**20
        assert robot.error is None, robot.error
        assert session.worker_alive and snap.status == "playing", snap.message

    # The filter's rate in each third of the run.
    times = np.array([t for t, _ in processed])
    counts = np.array([c for _, c in processed])
    edges = np.linspace(t_start, t_end, 4)
    thirds = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        inside = np.flatnonzero((times >= lo) & (times <= hi))
        thirds.append((counts[inside[-1]] - counts[inside[0]]) / (times[inside[-1]] - times[inside[0]]))
    ingest = snap.ingest
    span = [(r["times"][-1] - r["times"][0]) for r in watched if len(r["times"]) > 1]
    rates = [len(r["times"]) / s for r, s in zip(watched, span, strict=True)]
    gaps = [float(np.diff(r["times"]).max()) for r in watched]
    lags = [lag for r in watched for lag in r["lags"]]
    missed = [len(set(range(r["versions"][0], r["versions"][-1] + 1)) - set(r["versions"])) for r in watched]
    figures = {
        "duration_s": round(t_end - t_start, 1),
        "robot_frames_sent": robot.sent,
        "robot_rate_hz": round(robot.sent / (SOAK_S + 2.0), 2),
        "robot_late_max_ms": round(1e3 * max(robot.late_s, default=0.0), 1),
        "frames_assembled": ingest["frames_emitted"],
        "frames_processed": len(snap.history),
        "frames_dropped": ingest["frames_dropped"],
        "refused": dict(ingest["rejected"]),
        "filter_rate_hz_by_third": [round(r, 2) for r in thirds],
        "watcher_rate_hz_min_median_max": [round(min(rates), 2), round(statistics.median(rates), 2),
                                           round(max(rates), 2)],
        "watcher_longest_gap_s": round(max(gaps), 3),
        "watcher_versions_not_seen_max": max(missed),
        "filter_ms_per_frame_median_max": [round(statistics.median(filter_ms), 1), round(max(filter_ms), 1)],
        "frame_to_watcher_ms_median_p95_max": [round(1e3 * float(np.median(lags)), 1),
                                               round(1e3 * float(np.percentile(lags, 95)), 1),
                                               round(1e3 * max(lags), 1)],
        "rest_estimate_ms_median_max": [round(statistics.median(rest_ms), 1), round(max(rest_ms), 1)],
        "rss_mib_start_end": [round(rss0), round(rss1)],
        "kept_states_mib": round(kept_mib, 1),
        "live_images_mib": round(snap.num_frames * (log[0].rgb.nbytes + log[0].depth_m.nbytes) / 2**20, 1),
        "load_average": os.getloadavg(),
    }
    print("\nsoak figures:", json.dumps(figures, indent=1))
    assert ingest["rejected"] == {} and ingest["frames_emitted"] >= 0.9 * RATE_HZ * SOAK_S
    assert ingest["frames_taken"] + ingest["frames_dropped"] >= ingest["frames_emitted"] - 1
    assert min(thirds) >= 0.7 * max(thirds), thirds  # the rate is held through the run
    filter_rate = len(snap.history) / (t_end - t_start)
    assert min(rates) >= 0.8 * min(filter_rate, 30.0), (rates, filter_rate)  # every watcher keeps up
    assert max(gaps) < 2.0
    assert rss1 - rss0 < 300.0
