"""What every router of the console API shares: the session, the access policy, the client bounds, and how a
command is sent."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Iterator
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

from fastapi import HTTPException
from fastapi.responses import JSONResponse

from app.console.api_models import state_dict
from app.console.auth import AccessPolicy, LoginThrottle
from app.console.client_faults import ClientFaults
from app.console.commands import CommandError, Interrupted, NotAvailable, NotReady
from app.console.session import ConsoleSession
from app.console.user_text import printable
from bevpf_core.config.schema import ServerConfig

logger = logging.getLogger("bevpf.console")

MAX_MAP_VIEWS = ServerConfig().max_map_views
"""The map views served at once by default (`ServerConfig.max_map_views`)."""
MAX_STREAM_CLIENTS = ServerConfig().max_stream_clients
"""The state streams served at once by default (`ServerConfig.max_stream_clients`)."""


def status_code(exc: BaseException) -> int:
    """The HTTP status of a command's error: 409 not possible now, 404 no such file, 400 bad arguments."""
    if isinstance(exc, NotAvailable | NotReady | Interrupted):
        return 409
    if isinstance(exc, FileNotFoundError):
        return 404
    if isinstance(exc, ValueError | IndexError | TypeError | ArithmeticError | CommandError):
        return 400  # ArithmeticError: e.g. an overflow the parameters cause inside the filter
    return 500


TRY_AGAIN_LATER = 1013
"""The websocket close code of a client refused because the console serves as many as it may (RFC 6455 §7.4.1)."""


class ConnectionSlots:
    """At most `limit` connections of one kind at once (map views, state streams); the next is refused.

    Taken and released on the event loop only (no lock: every route runs there), before any ``await``
    that could let another connection of the same kind in between the check and the count.

    Args:
        what: the connections in the plural, as the refusal names them ("map views").
        limit: the most served at once (≥ 1).

    Attributes:
        what, limit: as given. in_use: connections holding a slot now.

    Raises:
        ValueError: a limit below 1.
    """

    def __init__(self, what: str, limit: int) -> None:
        if limit < 1:
            raise ValueError(f"the console must serve at least one of its {what}, got a limit of {limit}")
        self.what = what
        self.limit = int(limit)
        self.in_use = 0

    @property
    def refusal(self) -> str:
        """The close reason a refused client gets (within the 123 bytes a close frame carries)."""
        return f"the console serves at most {self.limit} {self.what}; try again later"

    @contextlib.contextmanager
    def hold(self) -> Iterator[bool]:
        """Inside: True and one slot held (released on exit), or False when all are in use."""
        if self.in_use >= self.limit:
            yield False
            return
        self.in_use += 1
        try:
            yield True
        finally:
            self.in_use -= 1


@dataclass
class ApiContext:
    """The console app's shared state (one per `create_app`).

    Attributes:
        session: the session the routes drive.
        policy: who may watch and control.
        command_wait_s: how long a command route waits before answering 202 with the state so far.
        hub: the state stream's fan-out (`routes.stream.StateHub`).
        started: `time.monotonic()` when the app was made (the health route's uptime).
        http: the lifespan's shared clients (``"client"``: the httpx client of the viser proxy).
        login_throttle: wrong tokens per address at ``/login`` (`app.console.auth.LoginThrottle`).
        faults: the bounded, rate-limited log of client faults (`app.console.client_faults`).
        map_views: the map views (``/viser`` websockets) served at once (`ConnectionSlots`).
        streams: the state streams (``/api/stream`` websockets) served at once.
    """

    session: ConsoleSession
    policy: AccessPolicy
    command_wait_s: float
    hub: Any
    started: float = field(default_factory=time.monotonic)
    http: dict[str, Any] = field(default_factory=dict)
    login_throttle: LoginThrottle = field(default_factory=LoginThrottle)
    faults: ClientFaults = field(default_factory=lambda: ClientFaults(logger))
    map_views: ConnectionSlots = field(default_factory=lambda: ConnectionSlots("map views", MAX_MAP_VIEWS))
    streams: ConnectionSlots = field(default_factory=lambda: ConnectionSlots("state streams", MAX_STREAM_CLIENTS))

    async def command(self, cmd: Any) -> JSONResponse | dict[str, Any]:
        """Send one command to the session; the state after it, 202 with the state so far when it takes
        longer than `command_wait_s`, or the command's error as 4xx (its message says what was wrong)."""
        future: Future = self.session.submit(cmd)
        try:
            snapshot = await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(future)), self.command_wait_s)
        except TimeoutError:
            return JSONResponse(status_code=202, content=state_dict(self.session.snapshot(), self.session))
        except Exception as exc:  # the command's own error: its message says what was wrong
            code = status_code(exc)
            if code == 500:
                logger.exception("console: %s failed", type(cmd).__name__)
            raise HTTPException(status_code=code, detail=printable(str(exc))) from None
        return state_dict(snapshot, self.session)
