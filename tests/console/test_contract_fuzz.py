"""Contract fuzzing of real consoles on loopback: every REST route from the console's own OpenAPI document
(schemathesis), and hostile messages on the two websockets (hypothesis), all with the operator token.

- **REST** (`test_every_rest_route_keeps_its_contract`): schemathesis reads ``/openapi.json`` of a
  running console and generates valid and invalid requests for every operation (every route, every
  method). Each answer is below 500 (`not_a_server_error`), a 2xx answer matches the route's response
  schema (`response_schema_conformance`), ``GET /api/state`` answers 200 after every example, and a
  refused request (4xx) or a read (GET) changed nothing: the filter state (frame, cursor, estimate,
  parameters, log, speed …) is the same, and the events gained at most the one naming the refused
  command (`assert_unchanged`). Playback and seeks an example started are paused before the next one.
- **Ingest** (`test_hostile_ingest_messages_never_break_the_link`): binary and text messages with deep
  nesting, huge integers, lone surrogates (JSON escapes), NaN / Infinity tokens, truncated binaries,
  random bytes and valid-looking headers with wrong fields, between valid frames of the test bag. The
  link stays open, every message is answered for (the connection's counters add up, its refusals are
  the ones ``GET /api/ingest/status`` counts, by reason), a status request afterwards is answered, the
  state answers, and the frames that got through are all in the journal and the trajectory.
- **Stream** (`test_hostile_stream_messages_never_break_the_link`): the same kinds of text and binary
  messages to ``/api/stream?ack=1`` (at most its 4 KiB limit: larger ones close with 1009, as
  documented, tested in test_security.py); after each example the stream still acknowledges and
  pushes the next state.

Budgets (environment variables; the defaults are the suite's, ~60 s on the 2-core test machine):
``BEVPF_FUZZ_REST_EXAMPLES`` (REST requests in all: up to 6 cases of each operation in each generation
mode, then random sequences of 1-8 cases of any operation; default 800), ``BEVPF_FUZZ_INGEST_MESSAGES``
and ``BEVPF_FUZZ_STREAM_MESSAGES`` (hostile messages, in examples of up to 20 / 12; default 1000 and
600). Examples come in rounds of 100, round k with hypothesis seed k: every run is the same series.
`tools/fuzz_console.py` (``make fuzz``) runs the long budgets. Each test prints its figures and, with ``BEVPF_FUZZ_SUMMARY=F``,
appends them to F as one JSON line.
"""

from __future__ import annotations

import itertools
import json
import os
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import requests
import schemathesis
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import response_schema_conformance
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from app.console.auth import AccessPolicy
from app.console.commands import Pause
from bevpf_core.data import open_log
from bevpf_core.live import IngestClient, codec

from .conftest import serve_console, wait_until
from .test_fuzz import FLOATS, INTS, JSON, check_journal_and_trajectory

REST_EXAMPLES = int(os.environ.get("BEVPF_FUZZ_REST_EXAMPLES", "800"))
PER_OPERATION_EXAMPLES = 6
INGEST_MESSAGES = int(os.environ.get("BEVPF_FUZZ_INGEST_MESSAGES", "1000"))
STREAM_MESSAGES = int(os.environ.get("BEVPF_FUZZ_STREAM_MESSAGES", "600"))
ROUND_EXAMPLES = 100
TOKEN = "contract-fuzz-operator-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
TIMEOUT_S = 120.0
SETTLE_S = 60.0
STREAM_MAX_MESSAGE_BYTES = 4096  # routes.stream.STREAM_MAX_CLIENT_MESSAGE_BYTES: larger ones close the stream (1009)
SETTINGS = {"deadline": None, "derandomize": True, "database": None, "suppress_health_check": list(HealthCheck)}

pytestmark = [
    pytest.mark.slow,
    # websockets' masking keys use `random` (hypothesis notices), and a failing example's repr can be large.
    pytest.mark.filterwarnings("ignore::hypothesis.errors.HypothesisDeprecationWarning"),
    pytest.mark.filterwarnings("ignore:Generating overly large repr:hypothesis.errors.HypothesisWarning"),
]


def report(test: str, **figures: Any) -> None:
    """Print a test's figures, and append them as one JSON line to ``$BEVPF_FUZZ_SUMMARY`` when it is set."""
    print(f"\n{test}: " + ", ".join(f"{k} {v}" for k, v in figures.items()))
    target = os.environ.get("BEVPF_FUZZ_SUMMARY")
    if target:
        with Path(target).open("a", encoding="utf-8") as out:
            out.write(json.dumps({"test": test, **figures}) + "\n")


def seeded_rounds(strategy: st.SearchStrategy, body: Callable[[Any], None], count: Callable[[], int],
                  total: int) -> None:
    """Run `body` on examples of `strategy` until `count()` reaches `total`: rounds of `ROUND_EXAMPLES`
    examples, round k with seed k (a fixed series: one derandomized run would stop early once it has
    seen its distinct examples).

    Raises:
        AssertionError: a round that did not raise `count()` (nothing would ever end the rounds).
    """
    for round_ in itertools.count():
        start = count()
        if start >= total:
            return

        @seed(round_)
        @settings(max_examples=ROUND_EXAMPLES, **{**SETTINGS, "derandomize": False})
        @given(strategy)
        def example(value: Any) -> None:
            if count() < total:
                body(value)

        example()
        assert count() > start, f"round {round_} of the examples sent nothing"


# ------------------------------------------------------------------------------------------- REST

VOLATILE = ("version", "message", "status", "events")
"""State fields a refused command changes by design: it is an event and the message (status "error")."""


def settle(http: httpx.Client) -> dict[str, Any]:
    """The state once nothing runs in the background: pause a playback, a seek or a search an example started."""
    state = http.get("/api/state")
    assert state.status_code == 200, (state.status_code, state.text[:300])
    data = state.json()
    if data["playing"] or data["progress"] is not None:
        assert http.post("/api/pause").status_code == 200

        def settled() -> dict[str, Any] | None:
            data = http.get("/api/state").json()
            return data if not data["playing"] and data["progress"] is None else None

        data = wait_until(settled, SETTLE_S, "the session to settle after a pause")
    return data


def assert_unchanged(before: dict[str, Any], after: dict[str, Any], what: str) -> None:
    """`after` is the state `before` with nothing changed, or with at most one new event (a refused command's).

    A request refused before it reaches the session (422, 404 …) or a read changes nothing at all; a
    command the session refuses adds one event naming it, sets the message, and bumps the version.
    """
    core = {k: v for k, v in before.items() if k not in VOLATILE}
    assert {k: v for k, v in after.items() if k not in VOLATILE} == core, what
    old, new = before["events"], after["events"]
    if new == old:
        assert after["version"] == before["version"] and after["message"] == before["message"], what
        return
    kept = old[len(old) - len(new) + 1:] if len(new) <= len(old) else None
    assert new[:-1] == (old if len(new) == len(old) + 1 else kept), (what, old[-3:], new[-3:])
    assert after["version"] > before["version"] and after["status"] == "error", what


def rest_operations(base_url: str) -> list[schemathesis.APIOperation]:
    """Every operation of the running console's OpenAPI document."""
    document = httpx.get(f"{base_url}/openapi.json", headers=AUTH, timeout=TIMEOUT_S)
    assert document.status_code == 200
    schema = schemathesis.openapi.from_dict(document.json())
    return [result.ok() for result in schema.get_all_operations()]


def has_inputs(operation: schemathesis.APIOperation) -> bool:
    """The operation takes a body or parameters (else invalid data cannot be generated for it)."""
    return bool(operation.body) or any(len(p) for p in (operation.path_parameters, operation.query))


class ContractRun:
    """Sends schemathesis cases to the console at `base_url` and holds every answer to the contract.

    Attributes:
        codes: the statuses seen. covered: the operations (with the generation mode) that ran.
        state: the state after the last case (settled: nothing running in the background).
    """

    def __init__(self, base_url: str, http: httpx.Client, wire: requests.Session) -> None:
        self.base_url, self.http, self.wire = base_url, http, wire
        self.codes: Counter[int] = Counter()
        self.covered: set[str] = set()
        self.state = settle(http)

    def send(self, case: schemathesis.Case, mode: schemathesis.GenerationMode) -> None:
        """One case: below 500, a 2xx on its schema, the state answers after it, a refusal or a read changed nothing.

        Raises:
            AssertionError (or schemathesis' `FailureGroup`): the case broke the contract.
        """
        operation = case.operation
        label = f"{operation.method.upper()} {operation.path} ({mode.value})"
        before = self.state
        response = case.call(base_url=self.base_url, session=self.wire, timeout=TIMEOUT_S)
        code = response.status_code
        self.codes[code] += 1
        self.covered.add(label)
        checks = [not_a_server_error] + ([response_schema_conformance] if 200 <= code < 300 else [])
        case.validate_response(response, checks=checks)
        self.state = settle(self.http)  # GET /api/state answers 200 after every example
        if 400 <= code < 500 or operation.method.upper() == "GET":
            assert_unchanged(before, self.state, f"{label} answered {code}: {response.text[:200]}")

    def each_operation(self, operation: schemathesis.APIOperation, mode: schemathesis.GenerationMode,
                       examples: int) -> None:
        """Up to `examples` cases of one operation (fewer when hypothesis runs out of distinct ones)."""

        @settings(max_examples=examples, **SETTINGS)
        @given(case=operation.as_strategy(generation_mode=mode))
        def keeps_the_contract(case) -> None:
            self.send(case, mode)

        keeps_the_contract()

    def sequences(self, strategies: list[tuple[st.SearchStrategy, schemathesis.GenerationMode]], total: int) -> None:
        """Sequences of 1-8 cases of any operation (initialise, step, tune … in random orders) until `total`
        cases ran in all."""
        any_case = st.one_of([strategy.map(lambda case, m=mode: (case, m)) for strategy, mode in strategies])

        def send_all(cases: list[tuple[schemathesis.Case, schemathesis.GenerationMode]]) -> None:
            for case, mode in cases:
                self.send(case, mode)

        seeded_rounds(st.lists(any_case, min_size=1, max_size=8), send_all, lambda: sum(self.codes.values()), total)


def test_every_rest_route_keeps_its_contract(make_session):
    session = make_session()
    failures: list[str] = []
    skipped: list[str] = []
    started = time.monotonic()
    negative, positive = schemathesis.GenerationMode.NEGATIVE, schemathesis.GenerationMode.POSITIVE
    with serve_console(session, policy=AccessPolicy(token=TOKEN)) as running, \
            httpx.Client(base_url=running.url, timeout=TIMEOUT_S, headers=AUTH) as http, requests.Session() as wire:
        wire.headers.update(AUTH)
        operations = rest_operations(running.url)
        runs = [(op, mode) for op in operations for mode in (positive, negative) if mode is positive or has_inputs(op)]
        run = ContractRun(running.url, http, wire)
        # Every operation on its own first (every route, every method), then random sequences of all of them.
        for operation, mode in runs:
            label = f"{operation.method.upper()} {operation.path} ({mode.value})"
            try:
                run.each_operation(operation, mode, PER_OPERATION_EXAMPLES)
            except Unsatisfiable:  # e.g. a free-text path parameter: no request of it is invalid
                assert mode is negative, label
                skipped.append(label)
            except Exception as exc:  # noqa: BLE001 - every operation runs; the failures are listed at the end
                failures.append(f"{label}: {type(exc).__name__}: {str(exc)[:2000]}")
        strategies = [(op.as_strategy(generation_mode=mode), mode) for op, mode in runs
                      if f"{op.method.upper()} {op.path} ({mode.value})" not in skipped]
        if not failures:
            try:
                run.sequences(strategies, REST_EXAMPLES)
            except Exception as exc:  # noqa: BLE001 - reported with the figures below
                failures.append(f"a sequence: {type(exc).__name__}: {str(exc)[:2000]}")
        final = settle(http)
        assert http.get("/api/health").json()["worker_alive"]
    codes = run.codes
    report("REST contract fuzz", operations=len(operations), examples=sum(codes.values()),
           statuses=dict(sorted(codes.items())), server_errors=sum(n for c, n in codes.items() if c >= 500),
           failures=len(failures), negative_skipped=skipped, state_consistent=not failures,
           state_answers=final["version"] >= 0, wall_s=round(time.monotonic() - started, 1))
    assert not failures, "\n\n".join(failures)
    assert {op.path for op in operations} >= {"/api/state", "/api/init", "/api/params", "/api/seek", "/api/log"}
    assert run.covered == {f"{op.method.upper()} {op.path} ({m.value})" for op, m in runs} - set(skipped)
    assert sum(codes.values()) >= REST_EXAMPLES


# ----------------------------------------------------------------------------------- hostile messages

LONE_SURROGATES = st.sampled_from([r"\ud800", r"\udfff", r"\udc00x", r"a\ud83d", r"\ud83d\ud83d", r"\\\ud800"])
NON_FINITE = st.sampled_from(["NaN", "Infinity", "-Infinity", "1e999", "-1e999", "nan", "inf"])
HUGE_INTEGERS = st.one_of(st.integers(20, 5000).map(lambda n: "9" * n), st.integers(2**63, 2**200).map(str),
                          st.integers(-2**200, -1).map(str))


def deep(depth: int, opener: str) -> str:
    """`depth` nested arrays or objects as JSON text."""
    if opener == "[":
        return "[" * depth + "]" * depth
    return '{"a":' * depth + "0" + "}" * depth


DEEP = st.builds(deep, st.one_of(st.integers(1, 40), st.integers(900, 2040), st.integers(5000, 30000)),
                 st.sampled_from(["[", "{"]))
HOSTILE_VALUES = st.one_of(LONE_SURROGATES.map(lambda s: f'"{s}"'), NON_FINITE, HUGE_INTEGERS, DEEP,
                           JSON.map(lambda v: json.dumps(v, allow_nan=True)))
"""JSON value texts the standard encoder would never write (or refuse to), and plain odd ones."""


def hostile_object(fields: list[str]) -> st.SearchStrategy[str]:
    """A JSON object text: known and wrong field names (lone surrogates in keys too) with hostile values."""
    names = st.one_of(st.sampled_from(fields).map(json.dumps), LONE_SURROGATES.map(lambda s: f'"{s}"'),
                      st.text(max_size=8).map(json.dumps))
    return st.lists(st.tuples(names, HOSTILE_VALUES), max_size=6).map(
        lambda items: "{" + ",".join(f"{k}:{v}" for k, v in items) + "}")


def with_fields(head: str, values: st.SearchStrategy[str]) -> st.SearchStrategy[str]:
    """A header text starting with `head` (e.g. ``{"v":1,"type":"odometry"``) and hostile fields after it."""
    return values.map(lambda body: head + ("," + body[1:] if body != "{}" else "}"))


# ----------------------------------------------------------------------------------------- ingest

TYPES = ["rgb", "depth", "odometry", "camera_info", "gps", "status_request", "bogus", ""]
HEADER_FIELDS = ["stamp_ns", "encoding", "x", "y", "yaw", "width", "height", "K", "latitude_deg", "longitude_deg",
                 "has_fix", "cov_en_m2", "scale_m_per_unit", "T_robot_camera", "seq", "frame_id", "extra"]


def framed(header: bytes, payload: bytes, declared: int | None = None) -> bytes:
    """A binary ingest message: the 4-byte header length (or `declared`), the header, the payload."""
    n = len(header) if declared is None else declared
    return (n % 2**32).to_bytes(4, "big") + header + payload


def ingest_message_strategy(payloads: st.SearchStrategy[bytes], good: list[bytes]) -> st.SearchStrategy:
    """Messages to the ingest websocket: random headers (wrong types and fields), hostile JSON texts, truncated
    and mis-framed binaries, random bytes; some valid messages cut short."""
    random_header = st.fixed_dictionaries(
        {"v": st.one_of(st.just(1), INTS), "type": st.sampled_from(TYPES)},
        optional={name: st.one_of(JSON, INTS, FLOATS) for name in HEADER_FIELDS},
    ).map(lambda h: json.dumps(h, allow_nan=True))
    hostile_header = st.one_of(
        st.sampled_from(TYPES).flatmap(lambda t: with_fields(f'{{"v":1,"type":{json.dumps(t)}', hostile_object(
            HEADER_FIELDS))),
        HOSTILE_VALUES, hostile_object([*HEADER_FIELDS, "v", "type"]),
    )
    header = st.one_of(random_header, hostile_header)
    binary = st.builds(lambda h, p, n: framed(h.encode(), p, n), header, payloads,
                       st.one_of(st.none(), st.none(), st.integers(0, 2**32 + 5)))
    truncated = st.tuples(st.sampled_from(good), st.floats(0, 1, exclude_max=True)).map(
        lambda g: g[0][: int(len(g[0]) * g[1])])
    not_utf8 = st.builds(lambda b: framed(b'{"v":1,"type":"odometry","frame_id":"' + b + b'"}', b""),
                         st.sampled_from([b"\xed\xa0\x80", b"\xff\xfe", b"\xc0\xaf", b"\x80"]))
    return st.one_of(binary, header, truncated, not_utf8, st.binary(max_size=64), st.text(max_size=64))


def test_hostile_ingest_messages_never_break_the_link(make_live_session, console_world, tmp_path):
    log = open_log(console_world / "bags" / "route_00")
    frames = [log[i] for i in range(len(log))]
    jpeg = codec.encode_rgb(frames[0].rgb, "jpeg")
    png = codec.encode_depth(frames[0].depth_m, "png16")
    good = [framed(b'{"v":1,"type":"rgb","stamp_ns":1,"encoding":"jpeg"}', jpeg),
            framed(b'{"v":1,"type":"depth","stamp_ns":1,"encoding":"png16"}', png)]
    payloads = st.one_of(
        st.binary(max_size=256), st.just(jpeg), st.just(jpeg[: len(jpeg) // 2]), st.just(png), st.just(png[:40]),
        st.just(np.full((72, 96), np.nan, np.float32).tobytes()), st.just(b"\x89PNG\r\n\x1a\n" + b"\x00" * 30),
    )
    journal = tmp_path / "journal"
    session = make_live_session(journal_dir=journal)
    started = time.monotonic()
    with serve_console(session, policy=AccessPolicy(token=TOKEN)) as running:
        url = running.url.replace("http://", "ws://") + "/api/ingest"
        with IngestClient(url, token=TOKEN) as client, \
                httpx.Client(base_url=running.url, timeout=TIMEOUT_S, headers=AUTH) as http:
            clock = {"frame": 0}

            def valid_frame() -> None:
                """The next frame of the bag, a little after every stamp sent so far (the stream goes on)."""
                i = clock["frame"] % len(frames)
                f = frames[i]
                t = round((f.timestamp_s + clock["frame"] // len(frames) * 100.0) * 1e9)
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

            def messages_are_refused_or_used(example: tuple[list[bytes | str], bool]) -> None:
                messages, with_frame = example
                for message in messages:
                    client.send_raw(message)
                if with_frame:
                    valid_frame()
                status = client.status()  # a good message afterwards is answered: the link is up
                sent["n"] += len(messages)
                # Every message arrived (+ 4 of a frame, + the status request), none closed the connection.
                assert status.received == sent["received"] + len(messages) + 4 * with_frame + 1
                sent["received"] = status.received
                a = status.assembler
                assert sum(a["received"].values()) == sum(a["accepted"].values()) + sum(a["rejected"].values()) \
                    + a["pending"]
                counted = http.get("/api/ingest/status")  # the refusals, by reason, as the REST route counts them
                assert counted.status_code == 200 and counted.json()["rejected"] == status.rejected
                assert http.get("/api/state").status_code == 200 and session.worker_alive

            seeded_rounds(st.tuples(st.lists(ingest_message_strategy(payloads, good), min_size=1, max_size=20),
                                    st.booleans()), messages_are_refused_or_used, lambda: sent["n"], INGEST_MESSAGES)
            stats = http.get("/api/ingest/status").json()
            wait_until(lambda: session.assembler.stats().frames_taken + session.assembler.stats().frames_dropped
                       == session.assembler.stats().frames_emitted, TIMEOUT_S, "the last frame taken")
            snap = session.submit(Pause()).result(TIMEOUT_S)
        assert running.session.worker_alive
    rejected = stats["rejected"]
    report("ingest websocket fuzz", messages=sent["n"], valid_frames=clock["frame"], links_dropped=0,
           frames_emitted=stats["frames_emitted"], processed=len(snap.history), frames_dropped=stats["frames_dropped"],
           refusals=sum(rejected.values()), reasons=len(rejected), wall_s=round(time.monotonic() - started, 1))
    assert sent["n"] >= INGEST_MESSAGES and len(rejected) >= 6
    assert "message.undecodable" not in rejected, rejected  # every failure has its own named reason
    assert snap.frame_index is not None and len(snap.history) == snap.num_frames >= 2
    check_journal_and_trajectory(journal, processed=len(snap.history))


# ----------------------------------------------------------------------------------------- stream

ACK_FIELDS = ["ack", "version", "type", "seq"]
STREAM_MESSAGE = st.one_of(
    hostile_object(ACK_FIELDS), HOSTILE_VALUES,
    st.builds(lambda v: f'{{"ack":{v}}}', HOSTILE_VALUES),
    JSON.map(lambda v: json.dumps({"ack": v}, allow_nan=True)),
    st.binary(max_size=256), st.text(max_size=64),
    st.sampled_from([b"\xed\xa0\x80", b'{"ack": 1', b"\x00" * 16, b'{"ack": "\xff"}']),
).filter(lambda m: 0 < len(m) <= STREAM_MAX_MESSAGE_BYTES)


def test_hostile_stream_messages_never_break_the_link(make_session):
    session = make_session()
    sent = Counter()
    started = time.monotonic()
    with serve_console(session, policy=AccessPolicy(token=TOKEN)) as running, \
            httpx.Client(base_url=running.url, timeout=TIMEOUT_S, headers=AUTH) as http:
        url = running.url.replace("http://", "ws://") + "/api/stream?ack=1"
        with connect(url, additional_headers=AUTH, max_size=None, open_timeout=TIMEOUT_S) as ws:
            last = {"version": json.loads(ws.recv(timeout=TIMEOUT_S))["version"], "speed": 1.0}

            def the_stream_goes_on(messages: list[bytes | str]) -> None:
                for message in messages:
                    ws.send(message)
                    sent["text" if isinstance(message, str) else "binary"] += 1
                ws.send(json.dumps({"ack": last["version"]}))
                last["speed"] = 2.0 if last["speed"] == 1.0 else 1.0
                assert http.post("/api/speed", json={"factor": last["speed"]}).status_code == 200
                while True:  # the next state comes (states acknowledged by the junk may come first)
                    state = json.loads(ws.recv(timeout=TIMEOUT_S))
                    if state["speed"] == last["speed"]:
                        break
                    ws.send(json.dumps({"ack": state["version"]}))
                assert state["version"] > last["version"]
                last["version"] = state["version"]
                assert http.get("/api/state").status_code == 200

            try:
                seeded_rounds(st.lists(STREAM_MESSAGE, min_size=1, max_size=12), the_stream_goes_on,
                              lambda: sum(sent.values()), STREAM_MESSAGES)
            except ConnectionClosed as closed:
                pytest.fail(f"the state stream closed ({closed.rcvd}) after {sum(sent.values())} messages")
    report("stream websocket fuzz", messages=sum(sent.values()), by_kind=dict(sent), links_dropped=0,
           wall_s=round(time.monotonic() - started, 1))
    assert sum(sent.values()) >= STREAM_MESSAGES
