"""The state stream `/api/stream`: the state JSON whenever it changes, flow-controlled per client.

At most `ApiContext.streams.limit` clients at once (`ServerConfig.max_stream_clients`): the next is
accepted and closed at once with 1013 and the reason "the console serves at most N state streams; try
again later". What a client costs is its `LatestWinsSender` (the newest snapshot only, never a backlog),
in `StateHub.senders` while it is connected and gone when it leaves.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from app.console.api_models import state_dict
from app.console.bandwidth import LatestWinsSender, parse_ack
from app.console.routes.context import TRY_AGAIN_LATER, ApiContext
from app.console.snapshot import SessionSnapshot

_STREAM_MIN_INTERVAL_S = 0.03  # at most ~30 state messages per second per client
STREAM_ACK_WINDOW = 1
STREAM_MAX_CLIENT_MESSAGE_BYTES = 4096


class StateHub:
    """Offers each new snapshot to every `/api/stream` client's sender (worker thread → event loop)."""

    def __init__(self) -> None:
        self.loop: asyncio.AbstractEventLoop | None = None
        self.senders: set[LatestWinsSender] = set()

    def notify_threadsafe(self, snapshot: SessionSnapshot) -> None:
        loop = self.loop
        if loop is None or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
            loop.call_soon_threadsafe(self._offer, snapshot)

    def _offer(self, snapshot: SessionSnapshot) -> None:
        for sender in self.senders:
            sender.offer(snapshot)


def stream_router(ctx: ApiContext) -> APIRouter:
    """The ``/api/stream`` websocket."""
    session, hub = ctx.session, ctx.hub
    router = APIRouter()

    @router.websocket("/api/stream")
    async def stream(websocket: WebSocket) -> None:
        """The state JSON whenever it changes (at most every 30 ms). ``?ack=1``: the client acknowledges
        each state with ``{"ack": <version>}`` and gets the next one only then (one in flight: a slow
        client reads the newest state, never a backlog); ``?max_rate_hz=R``: at most R states a second.
        Beyond `ctx.streams.limit` clients: closed with 1013 (see the module docstring)."""
        with ctx.streams.hold() as admitted:
            if not admitted:
                await websocket.accept()
                await websocket.close(code=TRY_AGAIN_LATER, reason=ctx.streams.refusal)
                return
            await serve_stream(websocket)

    async def serve_stream(websocket: WebSocket) -> None:
        query = websocket.query_params
        try:
            max_rate_hz = float(query.get("max_rate_hz", "inf"))
        except ValueError:
            max_rate_hz = math.inf
        interval_s = min(max(_STREAM_MIN_INTERVAL_S, 1.0 / max_rate_hz), 10.0) if max_rate_hz > 0 \
            else _STREAM_MIN_INTERVAL_S
        acknowledged = query.get("ack", "").lower() in ("1", "true", "yes")
        await websocket.accept()

        async def send(snapshot: SessionSnapshot) -> None:
            await websocket.send_text(json.dumps(state_dict(snapshot, session)))

        sender: LatestWinsSender = LatestWinsSender(
            send, min_interval_s=interval_s, window=STREAM_ACK_WINDOW if acknowledged else None,
            key=lambda snapshot: snapshot.version,
        )
        hub.senders.add(sender)
        sender.offer(session.snapshot())

        async def drain() -> None:  # acknowledgements; notice the client leaving even when nothing changes
            with contextlib.suppress(WebSocketDisconnect):
                while True:
                    message = await websocket.receive()
                    if message["type"] == "websocket.disconnect":
                        return
                    data = message.get("text") or message.get("bytes") or ""
                    if len(data) > STREAM_MAX_CLIENT_MESSAGE_BYTES:
                        ctx.faults.report("stream_message", "a state-stream client sent %d bytes (closed)", len(data))
                        await websocket.close(code=1009, reason="the state stream takes no messages this large")
                        return
                    version = parse_ack(data if isinstance(data, str) else data.decode("utf-8", "replace"))
                    if version is not None:
                        sender.ack(version)

        tasks = [asyncio.create_task(drain()), asyncio.create_task(sender.run())]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            hub.senders.discard(sender)
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError):
                    await task

    return router
