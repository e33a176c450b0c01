"""The live-ingest websocket endpoint (`/api/ingest`) as a FastAPI router the console mounts.

One robot connection streams the messages of `bevpf_core.live.schema` (binary-framed images,
JSON odometry / camera info / GPS). Each message is parsed and handed to the sink on a worker
thread (decoding an image never blocks the event loop), strictly in arrival order per connection.
A bad message is refused with a named reason and counted; the connection stays open. The server
answers with JSON text messages: `welcome` on connect, and `status` (this connection's counters,
the last refusal and, for an assembler sink, its counters) on `status_request` and at most once per
`status_interval_s` after a refusal.

Usage::

    assembler = FrameAssembler(config.source, utm_epsg=geomap.epsg, bounds_utm=geomap.bounds_utm)
    app.include_router(ingest_router(assembler, max_message_bytes=16 << 20, authorize=check_token))
    # uvicorn: ws_max_size above max_message_bytes (larger messages close the connection with 1009;
    # up to max_message_bytes + 64 KiB they are refused and counted as "message.too_large")

Convention:
    Authorisation happens before the websocket is accepted: a refused client gets HTTP 403.
"""

from __future__ import annotations

import inspect
import logging
import time
from collections.abc import Awaitable, Callable

from fastapi import APIRouter, HTTPException, Request, WebSocket, WebSocketDisconnect
from starlette.concurrency import run_in_threadpool
from starlette.requests import HTTPConnection

from bevpf_core.live.assembler import FrameAssembler, Rejection
from bevpf_core.live.schema import (
    IngestLimits,
    IngestMessage,
    MessageRejected,
    StatusReply,
    StatusRequest,
    Welcome,
    decode_message,
)

__all__ = ["INGEST_PATH", "ingest_router"]

INGEST_PATH = "/api/ingest"
_log = logging.getLogger(__name__)

Sink = Callable[[IngestMessage], None] | FrameAssembler
Authorize = Callable[[HTTPConnection], bool | Awaitable[bool]]


class _Connection:
    """Counters of one websocket connection."""

    def __init__(self) -> None:
        self.received = 0
        self.rejected: dict[str, int] = {}
        self.last_rejection: Rejection | None = None
        self.last_status_s = -float("inf")
        self.unreported = False

    def count(self, rejections: tuple[Rejection, ...]) -> None:
        for r in rejections:
            self.rejected[r.reason] = self.rejected.get(r.reason, 0) + 1
            self.last_rejection = r
            self.unreported = True


def ingest_router(
    sink: Sink,
    *,
    max_message_bytes: int,
    authorize: Authorize | None = None,
    status_interval_s: float = 1.0,
    path: str = INGEST_PATH,
) -> APIRouter:
    """A router with the live-ingest websocket endpoint.

    Args:
        sink: a `FrameAssembler` (messages go to `submit`, refusals are counted in its stats too), or
            any callable taking an `IngestMessage`. A sink that raises (a callable's refusal, or a
            bug) refuses the message as "sink.error" (logged with its traceback); the connection
            goes on.
        max_message_bytes: the largest message accepted (bigger ones are refused, "message.too_large").
        authorize: called with the websocket before it is accepted, and with the request of the
            status endpoint (a starlette `HTTPConnection`: headers, query, client; sync or async);
            False refuses (HTTP 403). None: everyone may connect.
        status_interval_s: the least time between two unsolicited `status` messages.
        path: the endpoint's path.

    Returns:
        The `APIRouter` (mount it with `app.include_router(router)`): the websocket at `path` and,
        for an assembler sink, `GET {path}/status` with `AssemblerStats.to_dict()`.
    """
    if max_message_bytes <= 0:
        raise ValueError(f"max_message_bytes must be positive, got {max_message_bytes}")
    base = sink.limits if isinstance(sink, FrameAssembler) else IngestLimits()
    limits = base.model_copy(update={"max_message_bytes": int(max_message_bytes)})
    router = APIRouter()

    def handle(data: bytes | str, conn: _Connection) -> StatusRequest | None:
        """Parse and sink one message (on a worker thread); returns it when it asks for a status."""
        try:
            message = decode_message(data, limits)
        except MessageRejected as exc:
            if isinstance(sink, FrameAssembler):
                conn.count(sink.reject_unparsed(exc).rejections)
            else:
                kind = exc.reason.partition(".")[0]
                conn.count((Rejection(exc.reason, exc.detail, "unknown" if kind == "message" else kind),))
            return None
        header = message.header
        if isinstance(header, StatusRequest):
            return header
        try:
            if isinstance(sink, FrameAssembler):
                conn.count(sink.submit(message).rejections)
            else:
                sink(message)
        except Exception as exc:  # noqa: BLE001 - a failing sink must not end the robot's connection
            _log.exception("ingest sink failed on a %s message", header.type)
            conn.count((Rejection("sink.error", f"{type(exc).__name__}: {exc}", header.type,
                                  getattr(header, "stamp_ns", None), header.seq),))
        return None

    def status(conn: _Connection, seq: int | None) -> str:
        last = conn.last_rejection
        return StatusReply(
            seq=seq,
            received=conn.received,
            rejected=dict(conn.rejected),
            last_rejection=None if last is None else last.to_dict(),
            assembler=sink.stats().to_dict() if isinstance(sink, FrameAssembler) else None,
        ).model_dump_json()

    async def allowed(connection: HTTPConnection) -> bool:
        if authorize is None:
            return True
        verdict = authorize(connection)
        return bool(await verdict) if inspect.isawaitable(verdict) else bool(verdict)

    if isinstance(sink, FrameAssembler):

        @router.get(f"{path}/status")
        async def ingest_status(request: Request) -> dict:
            """The assembler's counters: messages received / accepted / refused by reason, frames
            assembled, dropped (latest wins) and taken, odometry re-anchors, recent refusals."""
            if not await allowed(request):
                raise HTTPException(status_code=403, detail="unauthorized")
            return sink.stats().to_dict()

    @router.websocket(path)
    async def ingest(websocket: WebSocket) -> None:
        """Robot → console sensor stream (schema: `bevpf_core.live.schema`)."""
        if not await allowed(websocket):
            await websocket.close(code=1008, reason="unauthorized")
            return
        await websocket.accept()
        peer = f"{websocket.client.host}:{websocket.client.port}" if websocket.client else "?"
        _log.info("ingest: %s connected", peer)
        conn = _Connection()
        welcome = Welcome(max_message_bytes=limits.max_message_bytes, max_header_bytes=limits.max_header_bytes)
        try:
            await websocket.send_text(welcome.model_dump_json())
            while True:
                event = await websocket.receive()
                if event["type"] == "websocket.disconnect":
                    break
                data = event.get("bytes")
                if data is None:
                    data = event.get("text", "")
                conn.received += 1
                request = await run_in_threadpool(handle, data, conn)
                now = time.monotonic()
                if request is not None or (conn.unreported and now - conn.last_status_s >= status_interval_s):
                    reply = await run_in_threadpool(status, conn, None if request is None else request.seq)
                    await websocket.send_text(reply)
                    conn.last_status_s, conn.unreported = now, False
        except WebSocketDisconnect:
            pass
        finally:
            _log.info("ingest: %s disconnected after %d messages (%d refused)", peer, conn.received,
                      sum(conn.rejected.values()))

    return router
