"""The map view (viser), proxied under `/viser/` on the console's own origin.

Why a proxy and how it works under the prefix: viser (1.1.1) cannot be mounted into FastAPI (it runs
its own `websockets` server, which also serves its single-file client, `client/build/index.html`).
The client connects its websocket to its own page URL with ``http`` → ``ws`` and the trailing slash
stripped (`getDefaultServerFromUrl` in viser's `client/src/App.tsx`), so a page loaded from
``/viser/`` connects to ``ws://<host>/viser``: that route (and ``/viser/``) is proxied to the viser
server with the ``viser-v1.1.1`` subprotocol passed through; HTTP requests under ``/viser/`` are
forwarded with httpx. One origin means one port to open and one place for authentication, and viser
itself is never reachable from outside.

At most `slots.limit` map views at once (`ServerConfig.max_map_views`): the next websocket is accepted
and closed at once with 1013 and the reason "the console serves at most N map views; try again later",
before any viser client (and so any per-browser scene state) exists for it. The proxy holds no buffer of
its own: each direction awaits its send (uvicorn waits for the browser's socket to drain, `websockets`
for viser's), so a slow browser holds back the viser client of its own connection only, whose messages
viser coalesces per scene node.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from typing import Any

from fastapi import APIRouter, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import RedirectResponse, Response

from app.console.client_faults import ClientFaults
from app.console.routes.context import TRY_AGAIN_LATER, ConnectionSlots

logger = logging.getLogger("bevpf.console")

VISER_WATCHER_MESSAGES = frozenset({"ViewerCameraMessage", "LocalStorageGetItemResponseMessage"})
"""The viser messages a watcher's map view may send (moving its own camera, answering the map view's lag
probe — a localStorage read that acts on nothing); the rest (clicks, drags, GUI input) would act on the
shared scene and the filter, and are dropped."""


_VISER_WATCHER_MAX_BYTES = 64 * 1024


_VISER_WS_MAX_BYTES = 64 * 2**20  # viser's own limit is 50 MB (get_render)


def viser_message_for_watcher(data: bytes | str) -> bool:
    """A watcher's map view may send this viser message (`VISER_WATCHER_MESSAGES`, small, well formed)."""
    if not isinstance(data, bytes) or len(data) > _VISER_WATCHER_MAX_BYTES:
        return False
    import msgspec

    try:
        decoded = msgspec.msgpack.decode(data)
    except (msgspec.DecodeError, ValueError, TypeError):
        return False
    return isinstance(decoded, dict) and decoded.get("type") in VISER_WATCHER_MESSAGES


def viser_router(viser_url: str | None, http: Callable[[], Any], faults: ClientFaults,
                 slots: ConnectionSlots) -> APIRouter:
    """The ``/viser`` routes: HTTP forwarded with the shared httpx client `http()`, the websocket both ways
    (a watcher's messages filtered by `viser_message_for_watcher`, those dropped reported to `faults`; at
    most `slots.limit` at once, the next closed with 1013); `viser_url` None: 503 / close 1011."""
    router = APIRouter()

    @router.get("/viser", include_in_schema=False)
    def viser_redirect() -> RedirectResponse:
        return RedirectResponse("/viser/")

    @router.get("/viser/{path:path}", include_in_schema=False)
    async def viser_http(path: str, request: Request) -> Response:
        if viser_url is None:
            raise HTTPException(503, detail="the map view (viser) is not running")
        import httpx

        headers = {"accept-encoding": request.headers.get("accept-encoding", "identity")}
        try:
            async with http().stream(
                "GET", f"{viser_url}/{path}", params=request.query_params, headers=headers
            ) as upstream:
                body = b"".join([chunk async for chunk in upstream.aiter_raw()])
        except httpx.HTTPError as exc:
            raise HTTPException(502, detail=f"the map view (viser at {viser_url}) did not answer: {exc}") from None
        keep = ("content-type", "content-encoding", "cache-control")
        return Response(body, status_code=upstream.status_code,
                        headers={k: upstream.headers[k] for k in keep if k in upstream.headers})

    async def viser_ws(websocket: WebSocket) -> None:
        with slots.hold() as admitted:
            if not admitted:
                await websocket.accept(subprotocol=next(iter(websocket.scope.get("subprotocols", [])), None))
                await websocket.close(code=TRY_AGAIN_LATER, reason=slots.refusal)
                return
            await proxy_ws(websocket)

    async def proxy_ws(websocket: WebSocket) -> None:
        if viser_url is None:
            await websocket.close(code=1011, reason="the map view (viser) is not running")
            return
        from websockets.asyncio.client import connect
        from websockets.exceptions import ConnectionClosed
        from websockets.typing import Subprotocol

        offered = [Subprotocol(p) for p in websocket.scope.get("subprotocols", []) if p.startswith("viser-v")]
        target = "ws" + viser_url.removeprefix("http")
        try:
            upstream = await connect(target, subprotocols=offered or None, max_size=_VISER_WS_MAX_BYTES,
                                     compression=None, open_timeout=10)
        except (OSError, TimeoutError) as exc:
            logger.warning("console: viser at %s refused the websocket: %s", target, exc)
            await websocket.close(code=1011, reason="the map view (viser) is not reachable")
            return
        await websocket.accept(subprotocol=upstream.subprotocol)
        operator = websocket.scope.get("bevpf.role", "operator") == "operator"

        async def to_viser() -> None:
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    return
                data = message.get("bytes")
                data = data if data is not None else message.get("text", "")
                if operator or viser_message_for_watcher(data):
                    await upstream.send(data)
                else:  # a watcher may move its own camera only: the rest is dropped, counted, logged within bounds
                    faults.report("viser_message", "a watcher's map view sent a %d-byte message it may not send "
                                  "(dropped)", len(data))

        async def to_browser() -> None:
            with contextlib.suppress(ConnectionClosed):
                async for data in upstream:
                    if isinstance(data, bytes):
                        await websocket.send_bytes(data)
                    else:
                        await websocket.send_text(data)

        tasks = [asyncio.create_task(to_viser()), asyncio.create_task(to_browser())]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, ConnectionClosed, RuntimeError):
                    await task
            code, reason = upstream.close_code, upstream.close_reason
            await upstream.close()
            with contextlib.suppress(RuntimeError, WebSocketDisconnect):  # the browser may be gone already
                await websocket.close(code=code if code and code != 1006 else 1000, reason=reason or "")

    # The client connects to its page URL without the trailing slash (`/viser`); accept both.
    router.add_api_websocket_route("/viser", viser_ws)
    router.add_api_websocket_route("/viser/", viser_ws)
    return router
