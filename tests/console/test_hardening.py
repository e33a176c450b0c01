"""What an outside probe of a running console found (issue 15), each reproduced on a real console on loopback:
lone surrogates in JSON text, the Origin's scheme, a parameter one route accepted and another refused,
refused commands journalled in full, and unthrottled login guesses."""

from __future__ import annotations

import json

import httpx
import pytest

from app.console.auth import AccessPolicy, LoginThrottle
from app.console.user_text import bounded_args, lone_surrogate_at, printable

from .conftest import serve_console

TOKEN = "operator-token-for-the-hardening-tests-0123"
TIMEOUT_S = 60.0
LONE = "\ud800"


def raw_json(text: str) -> dict:
    """A JSON body as bytes with the escape as sent on the wire (httpx would refuse to encode a lone surrogate)."""
    return {"content": text.encode("ascii"), "headers": {"Content-Type": "application/json"}}


@pytest.fixture(scope="module")
def console(console_config, console_world, console_checkpoint, tmp_path_factory):
    """A console on route_00 with a journal (no token: loopback)."""
    from app.console.session import ConsoleSession

    journal = tmp_path_factory.mktemp("hardening_journal")
    session = ConsoleSession.open(console_config, console_world / "bags" / "route_00", console_checkpoint,
                                  data_root=console_world / "bags", journal_dir=journal)
    with serve_console(session) as running:
        running.journal = journal
        yield running


def test_a_lone_surrogate_is_refused_where_it_enters_and_never_poisons_the_state(console):
    with httpx.Client(base_url=console.url, timeout=TIMEOUT_S) as http:
        bodies = {
            "/api/speed": r'{"factor": "\ud800"}',
            "/api/init": r'{"x": 1, "y": 2, "theta": 0, "frame": "\ud800"}',
            "/api/seek": r'{"frame": "\udfff"}',
            "/api/log": r'{"path": "\ud800"}',
            "/api/global_localise": r'{"region": "\ud800x"}',
        }
        for path, body in bodies.items():
            answer = http.post(path, **raw_json(body))
            assert answer.status_code == 422, (path, answer.status_code, answer.text)
            detail = answer.json()["detail"]
            assert detail[0]["type"] == "string_unicode" and detail[0]["loc"][0] == "body", (path, detail)
        # A key, and a value deep inside a parameter change.
        answer = http.put("/api/params", **raw_json(r'{"\ud800": 1, "tau_s": [1, {"a": "\udc00"}]}'))
        assert answer.status_code == 422
        # The state, the report and later commands answer for everyone; the events hold no unencodable text.
        for _ in range(3):
            state = http.get("/api/state")
            assert state.status_code == 200
            json.dumps(state.json(), ensure_ascii=False).encode("utf-8")
            assert http.get("/api/report").status_code == 200
            assert http.post("/api/reset").status_code == 200
        # A valid pair (an emoji as its surrogate escape) is ordinary text: refused only as a missing log.
        answer = http.post("/api/log", **raw_json(r'{"path": "\ud83d\ude00.bag"}'))
        assert answer.status_code in (400, 404) and "\U0001f600" in answer.json()["detail"]
        assert http.get("/api/state").status_code == 200


def test_text_is_made_printable_and_bounded_wherever_it_is_shown_back():
    assert printable("ok") == "ok"
    shown = printable(f"a{LONE}b")
    assert shown == "a\\ud800b" and shown.encode("utf-8")
    assert printable("x" * 5000, 100).startswith("x" * 100) and "4900 more characters" in printable("x" * 5000, 100)
    assert lone_surrogate_at({"a": [1, {"b": f"{LONE}"}]}) == ("a", 1, "b")
    assert lone_surrogate_at({f"k{LONE}": 1}) == ("k\\ud800",)
    assert lone_surrogate_at({"a": ["fine", "\U0001f600"]}) is None
    args = bounded_args({"path": "p" * (1 << 20), "frame": 3, "values": {"k": LONE}})
    assert args["frame"] == 3 and len(args["path"]) < 300 and args["values"].encode("utf-8")


def test_a_refused_command_is_journalled_bounded_not_with_its_whole_body(console):
    journal = console.journal / "journal.jsonl"
    before = journal.stat().st_size
    huge = "x" * 900_000  # under the 1 MiB body limit: the route takes it, the command is refused
    with httpx.Client(base_url=console.url, timeout=TIMEOUT_S) as http:
        answer = http.post("/api/log", json={"path": huge})
        assert answer.status_code in (400, 404)
        assert len(answer.text) < 10_000  # the error echoes the path bounded too
    added = journal.read_bytes()[before:]
    assert 0 < len(added) < 10_000, len(added)
    records = [json.loads(line) for line in added.decode("utf-8").splitlines()]
    refused = [r for r in records if r.get("type") == "command" and r.get("command") == "LoadLog"]
    assert refused and refused[-1]["ok"] is False and "more characters" in refused[-1]["args"]["path"]


def test_one_parameter_schema_for_every_route_that_takes_it(console):
    with httpx.Client(base_url=console.url, timeout=TIMEOUT_S) as http:
        put = http.put("/api/params", json={"init_sigma_xy_m": 1e308})
        assert put.status_code == 400 and "init_sigma_xy_m" in put.json()["detail"]
        assert http.get("/api/params").json()["params"]["init_sigma_xy_m"] == 3.0
        state = http.get("/api/state").json()
        x = (state["map"]["west"] + state["map"]["east"]) / 2
        y = (state["map"]["south"] + state["map"]["north"]) / 2
        init = http.post("/api/init", json={"x": x, "y": y, "theta": 0.0, "sigma_xy_m": 1e308})
        assert init.status_code == 422  # the same bound, in the request's schema
        assert http.put("/api/params", json={"tau_s": 0}).status_code == 400
        infinite = http.put("/api/params", **raw_json('{"resample_jitter": [0.1, 0.1, Infinity]}'))
        assert infinite.status_code == 400 and "resample_jitter" in infinite.json()["detail"]
        # The widest spread both accept still runs: the next frames are processed, not skipped.
        assert http.put("/api/params", json={"init_sigma_xy_m": 10_000.0}).status_code == 200
        assert http.post("/api/init", json={"x": x, "y": y, "theta": 0.0}).status_code == 200
        for _ in range(2):
            assert http.post("/api/step").status_code == 200
        state = http.get("/api/state").json()
        assert state["faults"]["frames_skipped"] == 0, state["events"]
        assert http.post("/api/params/reset").status_code == 200


def test_the_origin_is_compared_with_its_scheme(console):
    port = console.url.rsplit(":", 1)[1]
    with httpx.Client(base_url=console.url, timeout=TIMEOUT_S) as http:
        for origin in (f"https://127.0.0.1:{port}", f"ws://127.0.0.1:{port}", f"ftp://127.0.0.1:{port}"):
            refused = http.post("/api/reset", headers={"Origin": origin})
            assert refused.status_code == 403, origin
        assert http.post("/api/reset", headers={"Origin": f"http://127.0.0.1:{port}"}).status_code == 200


def test_login_guesses_are_throttled_per_address(console_config, console_checkpoint):
    from app.console.session import ConsoleSession

    session = ConsoleSession.open(console_config, None, console_checkpoint, live=True)
    with serve_console(session, policy=AccessPolicy(token=TOKEN)) as running, \
            httpx.Client(base_url=running.url, timeout=TIMEOUT_S) as http:
        codes = [http.get("/login", params={"token": f"wrong-guess-{i:04d}-xxxxxxxxxx"}, follow_redirects=False)
                 for i in range(200)]
        statuses = [c.status_code for c in codes]
        assert statuses[:5] == [403] * 5
        assert statuses.count(429) >= 190, statuses[:20]
        assert int(codes[-1].headers["retry-after"]) >= 1
        # Even the right token waits out the delay (a guesser cannot tell the difference).
        assert http.get("/login", params={"token": TOKEN}, follow_redirects=False).status_code == 429


def test_the_login_throttle_doubles_the_wait_and_forgets_on_success():
    now = [0.0]
    throttle = LoginThrottle(free_attempts=2, base_delay_s=1.0, max_delay_s=8.0, max_addresses=3, clock=lambda: now[0])
    for _ in range(2):
        throttle.failed("a")
        assert throttle.retry_after_s("a") == 0.0
    waits = []
    for _ in range(5):
        throttle.failed("a")
        waits.append(throttle.retry_after_s("a"))
    assert waits == [1.0, 2.0, 4.0, 8.0, 8.0]
    now[0] += 8.0
    assert throttle.retry_after_s("a") == 0.0
    throttle.succeeded("a")
    throttle.failed("a")
    assert throttle.retry_after_s("a") == 0.0  # the count started again
    for address in ("b", "c", "d"):
        throttle.failed(address)
    assert len(throttle._failures) == 3  # bounded: the oldest address is forgotten


def test_a_deeply_nested_message_does_not_end_the_state_stream(console):
    """Found by test_contract_fuzz.py: `[[[…` 2000 deep (within the stream's 4 KiB) exhausted the JSON
    parser's recursion while reading an acknowledgement, which ended the client's stream."""
    from websockets.sync.client import connect

    with connect(console.url.replace("http://", "ws://") + "/api/stream?ack=1", open_timeout=TIMEOUT_S) as ws, \
            httpx.Client(base_url=console.url, timeout=TIMEOUT_S) as http:
        version = json.loads(ws.recv(timeout=TIMEOUT_S))["version"]
        for message in ("[" * 2000, '{"ack":' * 580, '{"ack": [' + "[" * 1500 + "]}", b"[" * 4000):
            ws.send(message)
        ws.send(json.dumps({"ack": version}))
        assert http.post("/api/speed", json={"factor": 2.0}).status_code == 200
        assert json.loads(ws.recv(timeout=TIMEOUT_S))["version"] > version  # the stream goes on
        assert http.post("/api/speed", json={"factor": 1.0}).status_code == 200
