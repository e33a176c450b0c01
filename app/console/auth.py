"""Who may do what on the console, and the limits every request is held to.

The policy (docs/console_security.md has the operator's view):

- The console binds 127.0.0.1 by default. Binding any other address needs an **operator token**:
  from ``--token-file``, else the environment variable ``BEVPF_TOKEN``, else one generated with
  `secrets.token_urlsafe` and printed once at start (`resolve_token`).
- With a token, **control** needs it: every HTTP method but GET / HEAD / OPTIONS (initialise, step,
  seek, tune, open a log, reset …) and the ingest websocket. A client sends it as
  ``Authorization: Bearer <token>``; a browser logs in once with ``GET /login?token=<token>``, which
  sets the ``bevpf_token`` cookie (HttpOnly, SameSite=Strict) the page then sends by itself. Tokens
  are compared with `hmac.compare_digest`.
- Everyone else **watches**: the GET routes, the state stream and the map view (the viser proxy
  passes a watcher's camera messages only: clicks, drags and GUI input are dropped).
- ``--private``: everything — the page, the API, the stream, the map view — needs the token;
  ``/login`` is the way in.
- Without a token (loopback only) control is open to whoever can reach 127.0.0.1: the users of this
  machine. Requests whose ``Host`` header is not a loopback name are refused (DNS rebinding), and so
  is, always, a control request or a websocket whose ``Origin`` is another site (a web page in the
  operator's browser; the scheme counts: an ``https://`` page is not the ``http://`` console). No CORS
  headers are ever sent.
- Wrong tokens at ``/login`` are throttled per client address (`LoginThrottle`: five free guesses,
  then 429 with ``Retry-After`` for 1 s, 2 s, 4 s … up to 5 min).
- HTTP bodies are limited to `MAX_BODY_BYTES` (413 beyond); websocket messages are limited per route
  (`app.console.api`), and by uvicorn's ``ws_max_size`` overall.

`ConsoleGuard` is the pure-ASGI middleware that applies all of this before a request reaches a
route; it records the caller's role in the scope (``scope["bevpf.role"]``: "operator" or "watcher").
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import os
import secrets
import stat
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal
from urllib.parse import urlsplit

from starlette.datastructures import Headers

__all__ = [
    "COOKIE_NAME",
    "MAX_BODY_BYTES",
    "MIN_TOKEN_LENGTH",
    "TOKEN_ENV",
    "AccessPolicy",
    "ConsoleGuard",
    "LoginThrottle",
    "is_loopback",
    "presented_token",
    "resolve_token",
    "token_file_is_shared",
]

TOKEN_ENV = "BEVPF_TOKEN"
COOKIE_NAME = "bevpf_token"
MIN_TOKEN_LENGTH = 16
MAX_BODY_BYTES = 1 << 20
"""Largest HTTP request body (the REST API's bodies are a few hundred bytes)."""
_SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})

Role = Literal["operator", "watcher"]


def is_loopback(host: str) -> bool:
    """`host` (an address or a name, as given to ``--host``) only reaches this machine."""
    name = host.strip().strip("[]").lower()
    if name == "localhost":
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


def _host_name(header: str | None) -> str | None:
    """The host name of a ``Host`` header value ("127.0.0.1:8080" → "127.0.0.1", "[::1]:80" → "::1")."""
    if not header:
        return None
    if header.startswith("["):
        return header[1:].partition("]")[0]
    return header.rpartition(":")[0] if header.count(":") == 1 else header


def _check_token(token: str, source: str) -> str:
    if len(token) < MIN_TOKEN_LENGTH:
        raise ValueError(f"{source}: the operator token must have at least {MIN_TOKEN_LENGTH} characters")
    if any(c.isspace() for c in token) or not token.isprintable():
        raise ValueError(f"{source}: the operator token must be printable, without spaces")
    return token


def resolve_token(
    host: str,
    *,
    token_file: Path | str | None = None,
    environ: Mapping[str, str] | None = None,
    private: bool = False,
) -> tuple[str | None, str]:
    """The operator token of a console and where it came from.

    Args:
        host: the address the console binds.
        token_file: a file holding the token (its first line; surrounding whitespace is ignored).
        environ: the environment to read `TOKEN_ENV` from (default `os.environ`).
        private: the console runs in private mode (then a token is needed on loopback too).

    Returns:
        (token, source): source is "file", "env", "generated" (a new `secrets.token_urlsafe(32)`:
        print it for the operator) or "none" (loopback, not private, no token given: no
        authentication).

    Raises:
        FileNotFoundError: no such token file. ValueError: the token is shorter than
        `MIN_TOKEN_LENGTH` or has spaces (the message names its source).
    """
    env = os.environ if environ is None else environ
    if token_file is not None:
        path = Path(token_file)
        if not path.is_file():
            raise FileNotFoundError(f"--token-file {path}: no such file")
        lines = path.read_text(encoding="utf-8").strip().splitlines()
        return _check_token(lines[0].strip() if lines else "", f"--token-file {path}"), "file"
    if env.get(TOKEN_ENV):
        return _check_token(env[TOKEN_ENV].strip(), f"${TOKEN_ENV}"), "env"
    if private or not is_loopback(host):
        return secrets.token_urlsafe(32), "generated"
    return None, "none"


def token_file_is_shared(path: Path | str) -> bool:
    """The token file can be read by other users (group or others have read permission)."""
    mode = Path(path).stat().st_mode
    return bool(mode & (stat.S_IRGRP | stat.S_IROTH))


@dataclass(frozen=True)
class AccessPolicy:
    """Who may watch and who may control (see the module docstring).

    Attributes:
        token: the operator token; None: no authentication (only for a console on loopback).
        private: watchers need the token too.
        ingest_path: the websocket path that counts as control (the live ingest).
    """

    token: str | None = None
    private: bool = False
    ingest_path: str = "/api/ingest"

    def __post_init__(self) -> None:
        if self.private and self.token is None:
            raise ValueError("a private console needs an operator token")
        if self.token is not None:
            _check_token(self.token, "the operator token")

    def token_matches(self, presented: str | None) -> bool:
        """`presented` is the operator token (constant-time comparison)."""
        if self.token is None or not presented:
            return False
        return hmac.compare_digest(presented.encode("utf-8", "surrogatepass"), self.token.encode("utf-8"))

    def role(self, headers: Mapping[str, str]) -> Role | None:
        """The caller's role from its headers: "operator" (or anyone, without a token), "watcher", or
        None (a private console and no valid token)."""
        if self.token is None or self.token_matches(presented_token(headers)):
            return "operator"
        return None if self.private else "watcher"


def presented_token(headers: Mapping[str, str]) -> str | None:
    """The token a request carries: ``Authorization: Bearer <token>``, else the `COOKIE_NAME` cookie."""
    auth = headers.get("authorization")
    if auth:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
    cookie = headers.get("cookie")
    if cookie:
        from http.cookies import CookieError, SimpleCookie

        jar = SimpleCookie()
        try:
            jar.load(cookie)
        except CookieError:
            return None
        if COOKIE_NAME in jar:
            return jar[COOKIE_NAME].value
    return None


def _same_origin(origin: str, host: str | None, scheme: str) -> bool:
    """`origin` is this server's own: the same host and port, and the same scheme as the connection
    (``ws`` counts as ``http``, ``wss`` as ``https``): an https page is not the http console's origin."""
    if not host or origin == "null":
        return False
    try:
        parts = urlsplit(origin)
    except ValueError:
        return False
    own = {"ws": "http", "wss": "https"}.get(scheme, scheme)
    return parts.scheme == own and own in ("http", "https") and parts.netloc.lower() == host.lower()


class LoginThrottle:
    """Wrong operator tokens per client address: after `free_attempts` wrong guesses, each next guess
    waits twice as long as the one before (from `base_delay_s`, at most `max_delay_s`); a right token
    clears the address. At most `max_addresses` are remembered (the oldest are forgotten).

    Args:
        clock: seconds, monotonic (injectable for tests).
    """

    def __init__(self, *, free_attempts: int = 5, base_delay_s: float = 1.0, max_delay_s: float = 300.0,
                 max_addresses: int = 4096, clock: Callable[[], float] = time.monotonic) -> None:
        self.free_attempts = int(free_attempts)
        self.base_delay_s = float(base_delay_s)
        self.max_delay_s = float(max_delay_s)
        self.max_addresses = int(max_addresses)
        self.clock = clock
        self._failures: OrderedDict[str, tuple[int, float]] = OrderedDict()  # address → (wrong guesses, blocked until)
        self._lock = threading.Lock()

    def retry_after_s(self, address: str) -> float:
        """Seconds until `address` may guess again (0: now)."""
        with self._lock:
            _, until = self._failures.get(address, (0, 0.0))
        return max(0.0, until - self.clock())

    def failed(self, address: str) -> None:
        """Count a wrong guess from `address`."""
        with self._lock:
            count, _ = self._failures.pop(address, (0, 0.0))
            count += 1
            extra = count - self.free_attempts
            delay = 0.0 if extra <= 0 else min(self.max_delay_s, self.base_delay_s * 2.0 ** (extra - 1))
            self._failures[address] = (count, self.clock() + delay)
            while len(self._failures) > self.max_addresses:
                self._failures.popitem(last=False)

    def succeeded(self, address: str) -> None:
        """A right token from `address`: forget its wrong guesses."""
        with self._lock:
            self._failures.pop(address, None)


class ConsoleGuard:
    """ASGI middleware: the Host / Origin checks, the access policy and the body limit.

    Args:
        app: the ASGI app behind it.
        policy: the access policy.
        max_body_bytes: the largest HTTP request body (413 beyond; the body is read before the route).
        open_paths: HTTP paths anyone may request (the login page).
    """

    def __init__(self, app: Any, *, policy: AccessPolicy, max_body_bytes: int = MAX_BODY_BYTES,
                 open_paths: frozenset[str] = frozenset({"/login"})) -> None:
        if max_body_bytes <= 0:
            raise ValueError(f"max_body_bytes must be positive, got {max_body_bytes}")
        self.app = app
        self.policy = policy
        self.max_body_bytes = int(max_body_bytes)
        self.open_paths = open_paths

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        method = scope.get("method", "GET") if kind == "http" else "GET"
        path = scope.get("path", "")
        if self.policy.token is None and not is_loopback(_host_name(headers.get("host")) or ""):
            await self._refuse(scope, receive, send, 403, "this console listens on loopback without a token: "
                               "requests must name a loopback host (127.0.0.1, localhost)")
            return
        origin = headers.get("origin")
        if origin is not None and (kind == "websocket" or method not in _SAFE_METHODS):
            if not _same_origin(origin, headers.get("host"), scope.get("scheme", "http")):
                await self._refuse(scope, receive, send, 403, f"cross-origin request from {origin[:100]} refused")
                return
        role = self.policy.role(headers)
        control = (path == self.policy.ingest_path) if kind == "websocket" else method not in _SAFE_METHODS
        if path not in self.open_paths:
            if role is None:
                if kind == "http" and method == "GET" and path == "/":  # a browser: to the login form
                    await send({"type": "http.response.start", "status": 303,
                                "headers": [(b"location", b"/login"), (b"content-length", b"0")]})
                    await send({"type": "http.response.body", "body": b""})
                    return
                await self._refuse(scope, receive, send, 401, "this console is private: log in with "
                                   "/login?token=<token> or send Authorization: Bearer <token>")
                return
            if control and role != "operator":
                await self._refuse(scope, receive, send, 401, "this action needs the operator token: send "
                                   "Authorization: Bearer <token> (the page: log in with /login?token=<token>)")
                return
        scope["bevpf.role"] = role or "watcher"
        if kind == "websocket":
            await self.app(scope, receive, send)
            return
        await self._http_with_limit(scope, receive, send, headers)

    async def _http_with_limit(self, scope: dict, receive: Any, send: Any, headers: Headers) -> None:
        length = headers.get("content-length")
        if length is not None:
            try:
                declared = int(length)
            except ValueError:
                await _respond(send, 400, "Content-Length is not a number")
                return
            if declared > self.max_body_bytes:
                await _respond(send, 413, f"request body of {declared} bytes: at most {self.max_body_bytes}")
                return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_body_bytes:
                await _respond(send, 413, f"request body over {self.max_body_bytes} bytes")
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        delivered = False

        async def replay() -> dict:
            nonlocal delivered
            if not delivered:
                delivered = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    @staticmethod
    async def _refuse(scope: dict, receive: Any, send: Any, status: int, detail: str) -> None:
        if scope["type"] == "websocket":
            message = await receive()  # websocket.connect
            if message["type"] == "websocket.connect":
                await send({"type": "websocket.close", "code": 1008, "reason": detail[:120]})
            return
        await _respond(send, status, detail, bearer=status == 401)


async def _respond(send: Any, status: int, detail: str, *, bearer: bool = False) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if bearer:
        headers.append((b"www-authenticate", b'Bearer realm="bevpf console"'))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})
