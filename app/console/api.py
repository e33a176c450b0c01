"""The console's web app: REST API, state websocket, the operator page, and a proxy to viser.

`create_app(session, viser_url=..., web_assets_dir=...)` returns a FastAPI app that serves, on one
origin (the routers are in `app.console.routes`, one module per job; the JSON models in
`app.console.api_models`):

- ``/`` — the operator page (`web_assets/index.html`) and ``/assets/*`` (the rest of `web_assets/`);
- ``/api/...`` — the REST API (OpenAPI at ``/docs``); every command route sends one command to the
  `ConsoleSession` and answers with the state after it (the small JSON of ``GET /api/state``);
- ``/api/stream`` — a websocket pushing that state JSON whenever the snapshot version changes (any
  number of browsers can watch one session; with ``?ack=1`` flow-controlled by acknowledgements, the
  newest state first: `app.console.bandwidth.LatestWinsSender`);
- ``/viser/`` — the viser client and its websocket, proxied to a viser server that listens on
  loopback only (`app.console.viser_proxy`).

At most `max_map_views` map views and `max_stream_clients` state streams at once (`ServerConfig`); the
next websocket of either is closed with 1013 "try again later" (`routes.context.ConnectionSlots`; the
resource bounds are in docs/console_security.md).

Every JSON body is checked for text that is not valid Unicode (a lone surrogate: 422 naming the
field, `app.console.user_text`) before a route sees it. Errors of a command come back as 4xx with ``{"detail": "<what was wrong>"}``: 400 bad arguments
(a pose off the map, an unknown parameter, a search region off the map or a whole-map search of a large
map), 404 no such log / panel, 409 not possible now (stepping before initialising, a seek interrupted,
a GPS region without a GPS fix, or not available in this session: global localisation without
BEV-Patch-PF, a live-source reset on a log). The server never answers 5xx to a request it understood:
those are bugs (logged with their traceback).

Access (`app.console.auth`): the `ConsoleGuard` middleware checks every request against the
`AccessPolicy` — control (every method but GET / HEAD / OPTIONS, and the ingest websocket) needs the
operator token when there is one, watchers get the GET routes, the stream and a view-only map (the
viser proxy drops a watcher's messages other than camera moves), a private console shows nothing
without the token; ``/login?token=`` sets the cookie the page uses; bodies over `MAX_BODY_BYTES`
get 413; no CORS. A live session (`ConsoleSession(live=True)`) also gets the ingest websocket
``/api/ingest`` and ``GET /api/ingest/status`` (`app.console.ingest`).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import AsyncIterator
from pathlib import Path

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from app.console.api_models import state_dict, validation_errors
from app.console.auth import MAX_BODY_BYTES, AccessPolicy, ConsoleGuard
from app.console.routes.access import access_router
from app.console.routes.context import (
    MAX_MAP_VIEWS,
    MAX_STREAM_CLIENTS,
    ApiContext,
    ConnectionSlots,
)
from app.console.routes.control import control_router
from app.console.routes.parameters import parameters_router
from app.console.routes.reading import PANEL_NAMES, reading_router
from app.console.routes.stream import StateHub, stream_router
from app.console.session import ConsoleSession
from app.console.user_text import lone_surrogate_at
from app.console.viser_proxy import viser_message_for_watcher, viser_router

__all__ = ["INGEST_MAX_MESSAGE_BYTES", "PANEL_NAMES", "create_app", "state_dict", "viser_message_for_watcher"]

logger = logging.getLogger("bevpf.console")

COMMAND_WAIT_S = 30.0
"""How long a command route waits for the session before answering 202 with the state so far."""
INGEST_MAX_MESSAGE_BYTES = 16 << 20
"""Live: the largest ingest message (bigger ones are refused and counted)."""


async def refuse_text_that_is_not_unicode(request: Request) -> None:
    """Refuse (422) a JSON body holding a lone UTF-16 surrogate, before any route sees it (`app.console.user_text`)."""
    if request.method in ("GET", "HEAD", "OPTIONS") or "json" not in request.headers.get("content-type", ""):
        return
    body = await request.body()  # cached by the request: the route reads it again for free
    if b"\\u" not in body:
        return  # raw UTF-8 cannot hold a lone surrogate; only a JSON escape can
    try:
        data = json.loads(body)
    except (ValueError, RecursionError):
        return  # not JSON: the route's own validation answers
    where = lone_surrogate_at(data, ("body",))
    if where is not None:
        raise RequestValidationError([{
            "type": "string_unicode", "loc": list(where),
            "msg": "the text holds a lone UTF-16 surrogate (\\ud800-\\udfff without its pair): not valid Unicode",
        }])


def create_app(
    session: ConsoleSession,
    *,
    viser_url: str | None,
    web_assets_dir: Path | str,
    command_wait_s: float = COMMAND_WAIT_S,
    policy: AccessPolicy | None = None,
    max_body_bytes: int = MAX_BODY_BYTES,
    ingest_max_message_bytes: int = INGEST_MAX_MESSAGE_BYTES,
    max_map_views: int = MAX_MAP_VIEWS,
    max_stream_clients: int = MAX_STREAM_CLIENTS,
) -> FastAPI:
    """The console's FastAPI app (see the module docstring for the routes).

    Args:
        session: the session it drives (owned by the caller: the app does not close it).
        viser_url: ``http://127.0.0.1:<port>`` of the viser server to proxy under ``/viser/``, or None
            (then ``/viser/`` answers 503).
        web_assets_dir: the folder of the operator page (`index.html`, scripts, styles).
        command_wait_s: how long a command route waits for the session before answering 202 with the
            state so far (a long forward seek).
        policy: who may watch and control (`app.console.auth.AccessPolicy`); default: no token (only
            right for a console on loopback).
        max_body_bytes: the largest HTTP request body (413 beyond).
        ingest_max_message_bytes: live: the largest ingest message (bigger ones are refused and counted).
        max_map_views: the map views (``/viser`` websockets) served at once; the next is closed with 1013.
        max_stream_clients: the state streams (``/api/stream``) served at once; the next is closed with 1013.

    Raises:
        ValueError: a client bound below 1.
    """
    web_assets_dir = Path(web_assets_dir)
    ctx = ApiContext(session=session, policy=policy or AccessPolicy(), command_wait_s=command_wait_s, hub=StateHub(),
                     map_views=ConnectionSlots("map views", max_map_views),
                     streams=ConnectionSlots("state streams", max_stream_clients))

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        import httpx

        ctx.hub.loop = asyncio.get_running_loop()
        unsubscribe = session.subscribe(ctx.hub.notify_threadsafe)
        ctx.http["client"] = httpx.AsyncClient(timeout=httpx.Timeout(30.0, connect=5.0))
        try:
            yield
        finally:
            unsubscribe()
            ctx.hub.loop = None
            await ctx.http["client"].aclose()

    app = FastAPI(
        title="bevpf console",
        version="1",
        description="The operator console of BEV-Patch-PF: drive the particle filter through a log, "
        "tune it live, download the trajectory and a report. Poses are UTM (easting, northing in metres; "
        "heading in radians counter-clockwise from east).",
        lifespan=lifespan,
    )
    app.state.context = ctx  # the shared state (`ApiContext`): what is connected, for tests and probes
    app.add_middleware(ConsoleGuard, policy=ctx.policy, max_body_bytes=max_body_bytes)

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's own handler echoes the input, which fails for NaN / inf, bytes that are not UTF-8 or lone
        # surrogates: `validation_errors` echoes printable text only.
        return JSONResponse(status_code=422, content={"detail": validation_errors(exc.errors())})

    app.include_router(access_router(ctx))
    app.include_router(reading_router(ctx), tags=["state"])
    checked = [Depends(refuse_text_that_is_not_unicode)]  # the routers that take JSON bodies
    app.include_router(parameters_router(ctx), tags=["parameters"], dependencies=checked)
    app.include_router(control_router(ctx), dependencies=checked)
    if session.live:
        from app.console.ingest import ingest_router

        assert session.assembler is not None
        app.include_router(
            ingest_router(session.assembler, max_message_bytes=ingest_max_message_bytes,
                          authorize=lambda conn: conn.scope.get("bevpf.role") == "operator"
                          or conn.scope["type"] == "http"),
            tags=["live"],
        )
    app.include_router(stream_router(ctx))
    app.include_router(viser_router(viser_url, lambda: ctx.http["client"], ctx.faults, ctx.map_views))

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        page = web_assets_dir / "index.html"
        if not page.is_file():
            raise HTTPException(404, detail=f"the operator page {page} is missing")
        return FileResponse(page, headers={"Cache-Control": "no-cache"})

    app.mount("/assets", StaticFiles(directory=web_assets_dir, check_dir=False), name="assets")
    return app
