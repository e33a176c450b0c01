"""A live console on loopback keeps the robot's ingest link open through hostile headers.

A 30 000-deep JSON header and a 5 000-digit integer once escaped the decoder (`RecursionError`,
`ValueError`) as "Exception in ASGI application" and closed the link; now each is refused by name,
counted, and the next good message on the same connection is accepted (`bevpf_core.live.schema`).
"""

from __future__ import annotations

import json
import struct

import httpx
from websockets.sync.client import connect

from bevpf_core.live.schema import OdometryHeader, encode_message

from .conftest import serve_console

TIMEOUT_S = 60.0


def _status(ws, seq: int) -> dict:
    """Ask for a status and return it (skipping the unsolicited ones a refusal may send first)."""
    ws.send(json.dumps({"v": 1, "type": "status_request", "seq": seq}))
    while True:
        reply = json.loads(ws.recv(timeout=TIMEOUT_S))
        if reply.get("seq") == seq:
            return reply


def test_a_deep_header_and_a_huge_integer_are_refused_and_the_link_stays_open(make_live_session):
    session = make_live_session()
    deep = ('{"v": 1, "type": "odometry", "stamp_ns": 1, "x": 0, "y": 0, "yaw": 0, "frame_id": '
            + "[" * 30_000 + "]" * 30_000 + "}").encode()
    digits = '{"v": 1, "type": "odometry", "stamp_ns": ' + "9" * 5000 + ', "x": 0, "y": 0, "yaw": 0}'
    with serve_console(session) as running, httpx.Client(base_url=running.url, timeout=TIMEOUT_S) as http:
        with connect(running.url.replace("http://", "ws://") + "/api/ingest", max_size=None) as ws:
            assert json.loads(ws.recv(timeout=TIMEOUT_S))["type"] == "welcome"
            ws.send(struct.pack(">I", len(deep)) + deep)  # binary frame, under the 64 KiB header limit
            ws.send(digits)  # text frame
            status = _status(ws, 1)
            assert status["received"] == 3 and status["rejected"] == {
                "message.header_too_deep": 1, "message.integer_too_long": 1}, status
            assert status["last_rejection"]["reason"] == "message.integer_too_long"
            ws.send(encode_message(OdometryHeader(stamp_ns=10**9, x=1.0, y=2.0, yaw=0.1)))  # the same connection
            status = _status(ws, 2)
            assert status["received"] == 5 and sum(status["rejected"].values()) == 2, status
        counters = http.get("/api/ingest/status").json()
    assert counters["accepted"] == {"odometry": 1}, counters
    assert counters["rejected"] == {"message.header_too_deep": 1, "message.integer_too_long": 1}, counters
