"""Fuzzing real consoles on loopback with hypothesis: random REST requests (paths, methods, JSON bodies with
huge, NaN, negative and wrongly typed values, broken JSON, traversal paths) and random ingest messages
(garbage framing, headers with random fields, corrupt images) between valid frames. The server answers
every request below 500, the worker stays alive, and nothing is lost: the ingest counters add up, every
processed frame is in the journal and in the trajectory file, and a session restarted on the journal
reaches the very same state.

`BEVPF_FUZZ_EXAMPLES` scales the number of examples (default 1: 200 examples each, some 1300 REST
requests and 1300 ingest messages plus 100 frames, ~30 s; 10 for a long run). Each test prints its counts.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from pathlib import Path

import httpx
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.console.journal import read_journal
from app.console.commands import Pause
from app.console.session import ConsoleSession
from bevpf_core.data import open_log
from bevpf_core.evaluation.trajectory import read_csv
from bevpf_core.live import IngestClient, codec

from .conftest import serve_console, wait_until

SCALE = float(os.environ.get("BEVPF_FUZZ_EXAMPLES", "1"))
REST_EXAMPLES = max(1, round(200 * SCALE))
INGEST_EXAMPLES = max(1, round(200 * SCALE))
TIMEOUT_S = 120.0
SETTINGS = dict(deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow,
                HealthCheck.function_scoped_fixture, HealthCheck.data_too_large])

pytestmark = [
    pytest.mark.slow,
    # websockets' masking keys use `random` (hypothesis notices), and a failing example's repr can be large.
    pytest.mark.filterwarnings("ignore::hypothesis.errors.HypothesisDeprecationWarning"),
    pytest.mark.filterwarnings("ignore:Generating overly large repr:hypothesis.errors.HypothesisWarning"),
]

# ----------------------------------------------------------------------------------------- strategies

FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-1e6, 1e6),
    st.sampled_from([0.0, -0.0, 1e-300, -1.0, 1e308, -1e308, 0.5, 3.0]),
)
INTS = st.one_of(st.integers(-10, 60), st.integers(-2**70, 2**70), st.sampled_from([0, -1, 2**31, 2**63, 10**30]))
SCALARS = st.one_of(st.none(), st.booleans(), INTS, FLOATS, st.text(max_size=20))
JSON = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                                           max_size=4), max_leaves=12)
PATHS_FOR_LOGS = st.one_of(
    st.sampled_from(["route_00", "route_01", "route_99", "../aerial.tif", "/etc/passwd", "route_00/metadata.yaml",
                     "..", ".", "", "a\x00b", "route_00/../route_01", "%2e%2e%2faerial.tif", "~/x", "x" * 5000]),
    st.text(max_size=40),
)


def near_map(bounds) -> st.SearchStrategy:
    """Poses inside (mostly) or just outside the map, so some initialisations succeed."""
    west, south, east, north = bounds
    return st.fixed_dictionaries(
        {"x": st.floats(west - 20, east + 20), "y": st.floats(south - 20, north + 20),
         "theta": st.floats(-4.0, 4.0)},
        optional={"frame": st.sampled_from(["utm", "latlon", "gps", "bogus"]),
                  "sigma_xy_m": st.one_of(st.floats(0, 10), FLOATS), "sigma_yaw_rad": st.one_of(st.floats(0, 1), FLOATS)},
    )


PARAM_VALUES = {
    "num_particles": st.one_of(st.integers(1, 64), INTS),
    "tau_s": st.one_of(st.floats(0.01, 2.0), FLOATS),
    "tau_alpha": FLOATS, "gamma": FLOATS, "sigma_ema_rate": FLOATS, "ess_threshold_frac": st.floats(0, 1),
    "resample_jitter": st.lists(st.one_of(st.floats(0, 1), FLOATS), min_size=0, max_size=4),
    "motion_noise_frac": st.lists(st.floats(0, 1), min_size=3, max_size=3),
    "motion_noise": st.sampled_from(["paper", "authors", "other"]), "use_uncertainty": SCALARS,
    "bogus": SCALARS,
}


def request_strategy(bounds) -> st.SearchStrategy:
    bodies = {
        ("post", "/api/init"): st.one_of(near_map(bounds), JSON),
        ("put", "/api/params"): st.one_of(st.dictionaries(st.sampled_from(sorted(PARAM_VALUES)), st.none(), max_size=3)
                                          .flatmap(lambda d: st.fixed_dictionaries({k: PARAM_VALUES[k] for k in d})),
                                          JSON),
        ("post", "/api/seek"): st.one_of(st.fixed_dictionaries({}, optional={"frame": INTS, "time_s": FLOATS}), JSON),
        ("post", "/api/speed"): st.one_of(st.fixed_dictionaries({"factor": FLOATS}), JSON),
        ("post", "/api/log"): st.one_of(st.fixed_dictionaries({"path": PATHS_FOR_LOGS}), JSON),
    }
    known = [("get", p) for p in ("/api/health", "/api/state", "/api/estimate", "/api/trajectory", "/api/history",
                                  "/api/params", "/api/params/export", "/api/logs", "/api/report", "/api/whoami",
                                  "/api/panels/rgb.png", "/api/panels/nope.png", "/", "/docs", "/openapi.json",
                                  "/viser/", "/assets/app.js", "/assets/../../etc/passwd", "/login")]
    known += [("post", p) for p in ("/api/step", "/api/step_back", "/api/play", "/api/pause", "/api/reset",
                                    "/api/rerun", "/api/global_localise", "/api/params/reset", "/api/live/reset")]
    with_body = st.sampled_from(sorted(bodies)).flatmap(
        lambda route: st.tuples(st.just(route[0]), st.just(route[1]), bodies[route].map(lambda b: ("json", b))))
    without_body = st.sampled_from(known).map(lambda r: (r[0], r[1], ("none", None)))
    junk = st.tuples(
        st.sampled_from(["get", "post", "put", "delete", "patch", "options", "head"]),
        st.one_of(st.sampled_from([p for _, p in known] + [p for _, p in bodies]),
                  st.text(alphabet=st.characters(codec="ascii", exclude_categories=["Cc"]), max_size=30).map(
                      lambda s: "/" + s.lstrip("/"))),
        st.one_of(JSON.map(lambda b: ("json", b)), st.binary(max_size=200).map(lambda b: ("raw", b)),
                  st.just(("huge", None)), st.just(("none", None))),
    )
    queries = st.one_of(st.just({}), st.dictionaries(st.sampled_from(["format", "token", "v", "x"]),
                                                      st.text(max_size=10), max_size=2))
    return st.tuples(st.one_of(with_body, without_body, junk), queries)


def send(http: httpx.Client, request) -> httpx.Response:
    (method, path, (kind, body)), params = request
    headers = {}
    content = None
    if kind == "json":
        content = json.dumps(body, allow_nan=True).encode()
        headers["content-type"] = "application/json"
    elif kind == "raw":
        content = body
        headers["content-type"] = "application/json"
    elif kind == "huge":
        content = b'{"pad": "' + b"x" * (2 << 20) + b'"}'
        headers["content-type"] = "application/json"
    return http.request(method.upper(), path, content=content, headers=headers, params=params)


# -------------------------------------------------------------------------------------- the journal


def check_journal_and_trajectory(folder: Path, processed: int | None = None) -> None:
    """Every start / step is in the journal and, by the trajectory rule (a row when the stamp advances,
    a new file after a fresh start), in the trajectory files, exactly."""
    records = read_journal(folder)
    ops = [r for r in records if r["type"] == "op"]
    segments: list[list[list[float]]] = [[]]
    for op in ops:
        if op["op"] in ("load", "fresh", "live_reset"):
            if segments[-1]:
                segments.append([])
        elif op["op"] in ("start", "step") and op.get("estimate") is not None:
            if not segments[-1] or op["t"] > segments[-1][-1][0]:
                segments[-1].append([op["t"], *op["estimate"]])
    files = sorted(folder.glob("trajectory.*.csv"), key=lambda p: int(p.suffixes[0][1:])) + [folder / "trajectory.csv"]
    written = [segment for segment in segments if segment]
    tables = []
    for path in files:
        lines = path.read_text().splitlines()
        if len(lines) > 1:
            traj = read_csv(path)  # a valid trajectory: finite, strictly increasing
            tables.append(np.column_stack([traj.t_s, traj.xy, traj.theta]))
    assert len(tables) == len(written)
    for table, segment in zip(tables, written, strict=True):
        want = np.array(segment)
        want[:, 3] = (want[:, 3] + math.pi) % (2 * math.pi) - math.pi
        np.testing.assert_allclose(table, want, rtol=0, atol=1e-12)
    if processed is not None:
        assert sum(1 for op in ops if op["op"] in ("start", "step")) == processed


# ------------------------------------------------------------------------------------------- REST


def test_random_rest_requests_never_break_the_console(console_config, console_world, console_checkpoint, tmp_path):
    journal = tmp_path / "journal"
    session = ConsoleSession.open(console_config, console_world / "bags" / "route_00", console_checkpoint,
                                  data_root=console_world / "bags", journal_dir=journal)
    codes: Counter[int] = Counter()
    with serve_console(session) as running, httpx.Client(base_url=running.url, timeout=TIMEOUT_S) as http:

        @settings(max_examples=REST_EXAMPLES, **SETTINGS)
        @given(st.lists(request_strategy(session.geomap.bounds_utm), min_size=1, max_size=16))
        def requests_are_answered(requests) -> None:
            for request in requests:
                response = send(http, request)
                codes[response.status_code] += 1
                assert response.status_code < 500, (request, response.status_code, response.text[:300])
            assert session.worker_alive

        requests_are_answered()
        health = http.get("/api/health").json()
        assert health["worker_alive"] and health["status"] == "ok"
        http.post("/api/pause")
        wait_until(lambda: not session.snapshot().playing and session.snapshot().progress is None, TIMEOUT_S)
        final = session.submit(Pause()).result(TIMEOUT_S)
    print(f"\nREST fuzz: {sum(codes.values())} requests, status codes {dict(sorted(codes.items()))}")
    assert sum(codes.values()) >= 3 * REST_EXAMPLES and any(200 <= c < 300 for c in codes)
    check_journal_and_trajectory(journal)
    # Nothing lost: a session restarted on the journal reaches the same state.
    again = ConsoleSession.open(console_config, console_world / "bags" / "route_00", console_checkpoint,
                                data_root=console_world / "bags", journal_dir=journal)
    try:
        wait_until(lambda: again.snapshot().resumed is not None, TIMEOUT_S, "the resume")
        snap = again.snapshot()
        assert snap.log_path == final.log_path and snap.frame_index == final.frame_index
        assert snap.params == final.params
        np.testing.assert_array_equal(snap.history.csv, final.history.csv)
        assert "identical" in snap.resumed or snap.frame_index is None, snap.resumed
    finally:
        again.close()


# ----------------------------------------------------------------------------------------- ingest

TYPES = ["rgb", "depth", "odometry", "camera_info", "gps", "status_request", "bogus", ""]
HEADER_FIELDS = ["stamp_ns", "encoding", "x", "y", "yaw", "width", "height", "K", "latitude_deg", "longitude_deg",
                 "has_fix", "cov_en_m2", "scale_m_per_unit", "T_robot_camera", "seq", "frame_id", "extra"]


def junk_message_strategy(payloads) -> st.SearchStrategy:
    header = st.fixed_dictionaries(
        {"v": st.one_of(st.just(1), INTS), "type": st.sampled_from(TYPES)},
        optional={name: st.one_of(JSON, INTS, FLOATS) for name in HEADER_FIELDS},
    )

    def frame(head: dict, payload: bytes, declared: int | None) -> bytes:
        raw = json.dumps(head, allow_nan=True).encode()
        n = len(raw) if declared is None else declared
        return (n % 2**32).to_bytes(4, "big") + raw + payload

    binary = st.builds(frame, header, payloads, st.one_of(st.none(), st.integers(0, 2**32 + 5)))
    text = header.map(lambda h: json.dumps(h, allow_nan=True))
    return st.one_of(binary, text, st.binary(max_size=64), st.text(max_size=64))


def test_random_ingest_messages_never_break_the_live_console(make_live_session, console_world, tmp_path):
    log = open_log(console_world / "bags" / "route_00")
    frames = [log[i] for i in range(len(log))]
    jpeg = codec.encode_rgb(frames[0].rgb, "jpeg")
    png = codec.encode_depth(frames[0].depth_m, "png16")
    payloads = st.one_of(
        st.binary(max_size=256), st.just(jpeg), st.just(jpeg[: len(jpeg) // 2]), st.just(png), st.just(png[:40]),
        st.just(np.full((72, 96), np.nan, np.float32).tobytes()), st.just(b"\x89PNG\r\n\x1a\n" + b"\x00" * 30),
    )
    journal = tmp_path / "journal"
    session = make_live_session(journal_dir=journal)
    with serve_console(session) as running:
        url = running.url.replace("http://", "ws://") + "/api/ingest"
        with IngestClient(url) as client, httpx.Client(base_url=running.url, timeout=TIMEOUT_S) as http:
            clock = {"frame": 0}

            def valid_frame() -> None:
                """The next frame of the bag, a little after every stamp sent so far (the stream goes on)."""
                i = clock["frame"] % len(frames)
                f = frames[i]
                lap = clock["frame"] // len(frames)
                t = round((f.timestamp_s + lap * 100.0) * 1e9)
                h, w = f.rgb.shape[:2]
                client.send_camera_info(t, f.K, w, h, T_robot_camera=f.T_robot_camera)
                client.send_odometry(t, *f.odom_pose)
                client.send_rgb(t, jpeg if i == 0 else f.rgb)
                client.send_depth(t, f.depth_m)
                clock["frame"] += 1

            valid_frame()
            wait_until(lambda: session.snapshot().num_frames == 1, TIMEOUT_S, "the first live frame")
            gt = frames[0].gt_pose_utm
            assert http.post("/api/init", json={"x": gt[0], "y": gt[1], "theta": gt[2]}).status_code == 200
            sent = {"n": 0, "received": client.status().received}

            @settings(max_examples=INGEST_EXAMPLES, **SETTINGS)
            @given(st.lists(junk_message_strategy(payloads), min_size=1, max_size=20), st.booleans())
            def messages_are_refused_or_used(messages, with_frame) -> None:
                for message in messages:
                    client.send_raw(message)
                if with_frame:
                    valid_frame()
                status = client.status()
                sent["n"] += len(messages)
                # Every message arrived (+ 4 of a frame, + the status request), none closed the connection.
                assert status.received == sent["received"] + len(messages) + 4 * with_frame + 1
                sent["received"] = status.received
                a = status.assembler
                assert sum(a["received"].values()) == sum(a["accepted"].values()) + sum(a["rejected"].values()) \
                    + a["pending"]
                assert session.worker_alive

            messages_are_refused_or_used()
            stats = http.get("/api/ingest/status").json()
            wait_until(lambda: session.assembler.stats().frames_taken + session.assembler.stats().frames_dropped
                       == session.assembler.stats().frames_emitted, TIMEOUT_S, "the last frame taken")
            snap = session.submit(Pause()).result(TIMEOUT_S)
        assert running.session.worker_alive
    rejected = stats["rejected"]
    print(f"\ningest fuzz: {sent['n']} random messages, {clock['frame']} valid frames; "
          f"frames emitted {stats['frames_emitted']}, processed {len(snap.history)}, dropped {stats['frames_dropped']}; "
          f"{sum(rejected.values())} refusals in {len(rejected)} reasons")
    assert sent["n"] >= 3 * INGEST_EXAMPLES and len(rejected) >= 6
    assert snap.frame_index is not None and len(snap.history) == snap.num_frames >= 2
    check_journal_and_trajectory(journal, processed=len(snap.history))
