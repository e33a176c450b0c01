"""Fuzzing a real console on loopback with hand-made hypothesis strategies: random REST requests (paths and
methods outside the API too, JSON bodies with huge, NaN, negative and wrongly typed values, broken JSON, raw
and oversized bodies, traversal paths). The server answers every request below 500, the worker stays
alive, and nothing is lost: every processed frame is in the journal and in the trajectory file, and a
session restarted on the journal reaches the very same state.

The contract fuzzing from the OpenAPI document (schemathesis) and the hostile websocket messages are in
test_contract_fuzz.py, which also uses the strategies and the journal check here.

`BEVPF_FUZZ_EXAMPLES` scales the number of examples (default 1: 200 examples, some 1300 REST requests,
~20 s; 10 for a long run). The test prints its counts.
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

from app.console.commands import Pause
from app.console.journal import read_journal
from app.console.session import ConsoleSession
from bevpf_core.evaluation.trajectory import read_csv

from .conftest import serve_console, wait_until

SCALE = float(os.environ.get("BEVPF_FUZZ_EXAMPLES", "1"))
REST_EXAMPLES = max(1, round(200 * SCALE))
TIMEOUT_S = 120.0
SETTINGS = {"deadline": None, "derandomize": True, "suppress_health_check": [
    HealthCheck.too_slow, HealthCheck.function_scoped_fixture, HealthCheck.data_too_large]}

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
        elif op["op"] in ("start", "step") and op.get("estimate") is not None and (
                not segments[-1] or op["t"] > segments[-1][-1][0]):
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
