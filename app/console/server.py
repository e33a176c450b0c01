"""Wiring the console together: viser on loopback, the map scene, the session, uvicorn on host:port.

`serve(session, host=..., port=...)` runs the console in the calling (main) thread until SIGINT or
SIGTERM (uvicorn's handlers), then stops the map view and viser and closes the session.
`start_console(...)` starts the same thing with uvicorn in a background thread and returns a
`RunningConsole` handle (for tests and embedding); `RunningConsole.stop()` undoes it.

Long-lived objects (the session with its network, the viser server, the scene) are created here, at
start-up, never at import.

Both take the access policy (`app.console.auth.AccessPolicy`): a console on any address but
loopback needs an operator token (`ValueError` without one); `bevpf console` resolves it with
`resolve_token` (a file, ``$BEVPF_TOKEN``, or a generated one it prints). Both take the client bounds
`max_map_views` and `max_stream_clients` (`ServerConfig`; see `app.console.api.create_app`).
"""

from __future__ import annotations

import contextlib
import io
import logging
import signal
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.console.auth import AccessPolicy, is_loopback
from app.console.routes.context import MAX_MAP_VIEWS, MAX_STREAM_CLIENTS
from app.console.session import ConsoleSession

__all__ = ["RunningConsole", "bind_socket", "serve", "start_console"]

logger = logging.getLogger("bevpf.console")


def bind_socket(host: str, port: int) -> socket.socket:
    """A listening TCP socket on host:port (port 0: a free port; read it from `getsockname()`).

    Raises:
        OSError: the address is in use or cannot be bound (the message names it).
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # IPPROTO_TCP explicitly: asyncio sets TCP_NODELAY only on sockets whose `proto` says TCP (accepted
    # sockets inherit it); with proto 0, Nagle + delayed ACKs add ~40 ms to every small response.
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise OSError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def _start_viser() -> Any:
    import viser

    # Loopback only: the browser reaches it through the FastAPI proxy under /viser/. viser prints
    # its own (loopback) URL even with verbose=False; the operator must use the console's URL instead.
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    logger.info("console: viser listens on 127.0.0.1:%d (proxied under /viser/)", server.get_port())
    return server


def _start_scene(viser_server: Any, session: ConsoleSession) -> Any:
    """The map view (`app.console.scene.MapScene`) on the viser server."""
    from app.console.scene import MapScene

    return MapScene(viser_server, session)


def _default_assets() -> Path:
    from app.paths import REPO_ROOT

    return REPO_ROOT / "web_assets"


def _uvicorn_server(app: Any) -> Any:
    import uvicorn

    from app.console.api import INGEST_MAX_MESSAGE_BYTES

    config = uvicorn.Config(
        app,
        log_level="warning",
        ws="websockets-sansio",
        # Any websocket message over this closes its connection (1009). Above the ingest limit, so a
        # too-large frame is refused and counted rather than dropping the robot's link.
        ws_max_size=INGEST_MAX_MESSAGE_BYTES + (128 << 10),
        lifespan="on",
        timeout_graceful_shutdown=3,
    )
    return uvicorn.Server(config)


def _check_policy(host: str, policy: AccessPolicy | None) -> AccessPolicy:
    policy = policy or AccessPolicy()
    if policy.token is None and not is_loopback(host):
        raise ValueError(f"--host {host}: a console on any address but loopback needs an operator token "
                         "(--token-file, $BEVPF_TOKEN, or let bevpf console generate one)")
    return policy


def _stop_scene(scene: Any) -> None:
    close = getattr(scene, "close", None)
    if callable(close):
        close()


def _url(host: str, port: int) -> str:
    shown = "127.0.0.1" if host in ("0.0.0.0", "") else ("[::1]" if host == "::" else host)
    return f"http://{shown}:{port}"


@dataclass
class RunningConsole:
    """A console started by `start_console`.

    Attributes:
        url: ``http://<host>:<port>`` of the console (the one URL for the operator).
        session: the session it drives.
        token: the operator token (None: no authentication).
        viser_server: the viser server (loopback only).
        viser_url: its ``http://127.0.0.1:<port>``.
        scene: the map scene, or None.
        app: the FastAPI app.
    """

    url: str
    session: ConsoleSession
    token: str | None
    viser_server: Any
    viser_url: str
    scene: Any
    app: Any
    _server: Any
    _thread: threading.Thread

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop uvicorn, the scene and viser (the session stays open: its owner closes it)."""
        self._server.should_exit = True
        self._thread.join(timeout_s)
        _stop_scene(self.scene)
        self.viser_server.stop()


def start_console(
    session: ConsoleSession,
    *,
    host: str = "127.0.0.1",
    port: int = 0,
    web_assets_dir: Path | str | None = None,
    startup_timeout_s: float = 30.0,
    policy: AccessPolicy | None = None,
    max_map_views: int = MAX_MAP_VIEWS,
    max_stream_clients: int = MAX_STREAM_CLIENTS,
) -> RunningConsole:
    """Start viser, the map scene and the web app (uvicorn in a background thread) for a session.

    Args:
        session: the session to serve.
        host, port: where the console listens (port 0: a free port, see `RunningConsole.url`).
        web_assets_dir: the operator page's folder (default: the repository's `web_assets/`).
        startup_timeout_s: how long to wait for uvicorn to accept connections.
        policy: who may watch and control; default: no token (loopback only).
        max_map_views, max_stream_clients: the map views and state streams served at once (the next is
            closed with 1013).

    Raises:
        ValueError: a host other than loopback without a token, a client bound below 1. OSError: host:port
        cannot be bound. RuntimeError: uvicorn did not start in time.
    """
    from app.console.api import create_app

    policy = _check_policy(host, policy)
    sock = bind_socket(host, port)
    viser_server = _start_viser()
    scene = None
    try:
        scene = _start_scene(viser_server, session)
        viser_url = f"http://127.0.0.1:{viser_server.get_port()}"
        app = create_app(session, viser_url=viser_url, web_assets_dir=web_assets_dir or _default_assets(),
                         policy=policy, max_map_views=max_map_views, max_stream_clients=max_stream_clients)
        server = _uvicorn_server(app)
        thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="bevpf-console-http",
                                  daemon=True)
        thread.start()
        deadline = time.monotonic() + startup_timeout_s
        while not server.started:
            if not thread.is_alive() or time.monotonic() > deadline:
                server.should_exit = True
                raise RuntimeError(f"the console's web server did not start on {host}:{sock.getsockname()[1]}")
            time.sleep(0.02)
    except BaseException:
        sock.close()
        _stop_scene(scene)
        viser_server.stop()
        raise
    return RunningConsole(
        url=_url(host, sock.getsockname()[1]),
        session=session,
        token=policy.token,
        viser_server=viser_server,
        viser_url=viser_url,
        scene=scene,
        app=app,
        _server=server,
        _thread=thread,
    )


def serve(
    session: ConsoleSession,
    *,
    host: str = "127.0.0.1",
    port: int = 8080,
    web_assets_dir: Path | str | None = None,
    policy: AccessPolicy | None = None,
    max_map_views: int = MAX_MAP_VIEWS,
    max_stream_clients: int = MAX_STREAM_CLIENTS,
) -> None:
    """Run the console in this thread until SIGINT / SIGTERM; then stop everything and close the session
    (the arguments as `start_console`).

    Raises:
        ValueError: a host other than loopback without a token, a client bound below 1. OSError: host:port
        cannot be bound (e.g. in use).
    """
    from app.console.api import create_app

    try:
        policy = _check_policy(host, policy)
        sock = bind_socket(host, port)
    except (OSError, ValueError):
        session.close()
        raise
    viser_server = _start_viser()
    scene = None
    try:
        scene = _start_scene(viser_server, session)
        app = create_app(session, viser_url=f"http://127.0.0.1:{viser_server.get_port()}",
                         web_assets_dir=web_assets_dir or _default_assets(), policy=policy,
                         max_map_views=max_map_views, max_stream_clients=max_stream_clients)
        server = _uvicorn_server(app)
        print(f"bevpf console: {_url(host, sock.getsockname()[1])} (Ctrl+C to stop)", flush=True)
        with _quiet_stop_signals():
            server.run(sockets=[sock])  # uvicorn shuts down gracefully on SIGINT / SIGTERM
    finally:
        sock.close()
        _stop_scene(scene)
        viser_server.stop()
        session.close()
    print("bevpf console: stopped", flush=True)


@contextlib.contextmanager
def _quiet_stop_signals() -> Iterator[None]:
    """While uvicorn runs, make SIGINT / SIGTERM ordinary stop requests.

    uvicorn handles both itself, then restores the previous handlers and raises the signal again;
    with Python's defaults that kills the process (SIGTERM) or raises KeyboardInterrupt (SIGINT) before
    the session and viser are closed. These handlers only record the signal, so `serve` returns.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, lambda *_: None) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
