"""What every router of the console API shares: the session, the access policy, and how a command is sent."""

from __future__ import annotations

import asyncio
import logging
import time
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

logger = logging.getLogger("bevpf.console")


def status_code(exc: BaseException) -> int:
    """The HTTP status of a command's error: 409 not possible now, 404 no such file, 400 bad arguments."""
    if isinstance(exc, NotAvailable | NotReady | Interrupted):
        return 409
    if isinstance(exc, FileNotFoundError):
        return 404
    if isinstance(exc, ValueError | IndexError | TypeError | ArithmeticError | CommandError):
        return 400  # ArithmeticError: e.g. an overflow the parameters cause inside the filter
    return 500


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
    """

    session: ConsoleSession
    policy: AccessPolicy
    command_wait_s: float
    hub: Any
    started: float = field(default_factory=time.monotonic)
    http: dict[str, Any] = field(default_factory=dict)
    login_throttle: LoginThrottle = field(default_factory=LoginThrottle)
    faults: ClientFaults = field(default_factory=lambda: ClientFaults(logger))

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
