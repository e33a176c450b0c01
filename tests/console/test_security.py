"""Access and limits on real consoles on loopback: loopback by default, the operator token (file, environment,
generated), control vs watching, private mode, the login cookie, data-root confinement, body and message
limits, no CORS, Host and Origin checks, view-only map for watchers."""

from __future__ import annotations

import asyncio
import json
import shutil

import httpx
import msgspec
import pytest
import viser
import websockets
import yaml
from viser import _messages as viser_messages

from app.console.api import INGEST_MAX_MESSAGE_BYTES, viser_message_for_watcher
from app.console.auth import COOKIE_NAME, MAX_BODY_BYTES, TOKEN_ENV, AccessPolicy, is_loopback, resolve_token
from bevpf_core.live import IngestClient, IngestConnectionError

from .conftest import serve_console, wait_until

TOKEN = "operator-token-for-the-tests-0123456789"
TIMEOUT_S = 60.0


def ws(running, path: str) -> str:
    return running.url.replace("http://", "ws://") + path


@pytest.fixture(scope="module")
def guarded(console_config, console_checkpoint):
    """A live console with an operator token (not private)."""
    from app.console.session import ConsoleSession

    session = ConsoleSession.open(console_config, None, console_checkpoint, live=True)
    with serve_console(session, policy=AccessPolicy(token=TOKEN)) as running:
        yield running


@pytest.fixture(scope="module")
def rooted(console_config, console_world, console_checkpoint, tmp_path_factory):
    """A console without a token on a data root holding a copy of route_00 and a symlink to a bag outside it."""
    from app.console.session import ConsoleSession

    tmp_path = tmp_path_factory.mktemp("rooted")
    root, outside = tmp_path / "root", tmp_path / "outside"
    root.mkdir()
    outside.mkdir()
    bags = console_world / "bags"
    for name, where in (("route_00", root), ("route_01", outside)):
        shutil.copytree(bags / name, where / name)
        sidecar = yaml.safe_load((bags / f"{name}.yaml").read_text())
        sidecar["metadata"]["map_path"] = str(console_world / "aerial.tif")
        (where / f"{name}.yaml").write_text(yaml.safe_dump(sidecar))
    (root / "escape").symlink_to(outside / "route_01", target_is_directory=True)
    (root / "escape.yaml").symlink_to(outside / "route_01.yaml")
    session = ConsoleSession.open(console_config, root / "route_00", console_checkpoint, data_root=root)
    with serve_console(session) as running:
        yield running


def test_the_console_binds_loopback_by_default_and_elsewhere_only_with_a_token(make_session):
    from app import cli
    from app.console.server import start_console

    assert cli.build_parser().parse_args(["console"]).host == "127.0.0.1"
    session = make_session()
    with pytest.raises(ValueError, match="needs an operator token"):
        start_console(session, host="0.0.0.0", port=0)
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.10")


def test_the_token_comes_from_a_file_the_environment_or_is_generated(tmp_path):
    path = tmp_path / "token"
    path.write_text(f"  {TOKEN}\n")
    assert resolve_token("0.0.0.0", token_file=path, environ={TOKEN_ENV: "x" * 20}) == (TOKEN, "file")
    assert resolve_token("0.0.0.0", environ={TOKEN_ENV: "e" * 20}) == ("e" * 20, "env")
    generated, source = resolve_token("0.0.0.0", environ={})
    assert source == "generated" and len(generated) >= 40
    assert resolve_token("0.0.0.0", environ={})[0] != generated
    assert resolve_token("127.0.0.1", environ={}) == (None, "none")
    assert resolve_token("127.0.0.1", environ={}, private=True)[1] == "generated"
    with pytest.raises(ValueError, match="at least 16 characters"):
        resolve_token("0.0.0.0", environ={TOKEN_ENV: "short"})
    with pytest.raises(FileNotFoundError, match="no such file"):
        resolve_token("0.0.0.0", token_file=tmp_path / "missing")
    policy = AccessPolicy(token=TOKEN)
    assert policy.token_matches(TOKEN)
    for wrong in (TOKEN[:-1] + "X", TOKEN[:-1], TOKEN + "0", "", None, "é" * len(TOKEN)):
        assert not policy.token_matches(wrong)
    with pytest.raises(ValueError, match="needs an operator token"):
        AccessPolicy(private=True)


def test_control_needs_the_token_and_everyone_else_watches(guarded):
    with httpx.Client(base_url=guarded.url, timeout=TIMEOUT_S) as http:
        assert http.get("/api/state").status_code == 200 and http.get("/api/params").status_code == 200
        assert http.get("/api/ingest/status").status_code == 200
        assert http.get("/api/whoami").json() == {"operator": False, "token_required": True, "private": False,
                                                   "live": True}
        for method, path in (("post", "/api/reset"), ("put", "/api/params"), ("post", "/api/init"),
                             ("post", "/api/live/reset"), ("delete", "/api/state")):
            refused = http.request(method, path, json={})
            assert refused.status_code == 401, (method, path)
            assert "operator token" in refused.json()["detail"] and refused.headers["www-authenticate"].startswith("Bearer")
        wrong = {"Authorization": f"Bearer {TOKEN[:-1]}X"}
        assert http.post("/api/reset", headers=wrong).status_code == 401
        right = {"Authorization": f"Bearer {TOKEN}"}
        assert http.post("/api/reset", headers=right).status_code == 200
        assert http.get("/api/whoami", headers=right).json()["operator"] is True
        assert http.put("/api/params", json={"tau_s": 0.5}, headers=right).json()["params"]["tau_s"] == 0.5
        # The browser: log in once, then the HttpOnly cookie carries the token.
        assert http.get("/login", params={"token": "wrong" * 5}, follow_redirects=False).status_code == 403
        login = http.get("/login", params={"token": TOKEN}, follow_redirects=False)
        assert login.status_code == 303 and login.headers["location"] == "/"
        cookie = login.headers["set-cookie"]
        assert cookie.startswith(f"{COOKIE_NAME}=") and "HttpOnly" in cookie and "SameSite=strict" in cookie
        assert http.post("/api/params/reset").status_code == 200  # the client keeps the cookie
        # Another site's page in the operator's browser sends the cookie too: refused by its Origin.
        evil = http.post("/api/reset", headers={"Origin": "http://evil.example"})
        assert evil.status_code == 403 and "cross-origin" in evil.json()["detail"]
        same = http.post("/api/reset", headers={"Origin": guarded.url})
        assert same.status_code == 200
        http.get("/logout")
        assert http.post("/api/reset").status_code == 401

    async def stream() -> dict:
        async with websockets.connect(ws(guarded, "/api/stream")) as c:
            return json.loads(await asyncio.wait_for(c.recv(), 30))

    assert asyncio.run(stream())["live"] is True  # watchers see the stream


def test_the_ingest_websocket_needs_the_token(guarded):
    with pytest.raises(IngestConnectionError, match="HTTP 403"):
        IngestClient(ws(guarded, "/api/ingest"))
    with IngestClient(ws(guarded, "/api/ingest"), token=TOKEN) as client:
        assert client.status().received >= 1


def test_a_watchers_map_view_cannot_change_the_scene(guarded):
    """Through the proxy, a watcher's GUI input is dropped; the operator's reaches viser."""
    checkbox = guarded.viser_server.gui.add_checkbox("security test", False)
    update = msgspec.msgpack.encode(
        viser_messages.GuiUpdateMessage(uuid=checkbox._impl.uuid, updates={"value": True}).as_serializable_dict())
    camera = msgspec.msgpack.encode(viser_messages.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 10.0), fov=1.0, near=0.1, far=100.0, image_height=480,
        image_width=640, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0)).as_serializable_dict())
    assert viser_message_for_watcher(camera) and not viser_message_for_watcher(update)
    assert not viser_message_for_watcher(b"\xc1 not msgpack") and not viser_message_for_watcher("text")

    async def send(headers: dict) -> None:
        async with websockets.connect(ws(guarded, "/viser"), subprotocols=[f"viser-v{viser.__version__}"],
                                      additional_headers=headers, max_size=None) as c:
            await asyncio.wait_for(c.recv(), 30)
            await c.send(camera)
            await c.send(update)
            await asyncio.sleep(0.5)

    asyncio.run(send({}))
    assert checkbox.value is False
    asyncio.run(send({"Authorization": f"Bearer {TOKEN}"}))
    wait_until(lambda: checkbox.value is True, 10, "the operator's GUI update")
    checkbox.remove()


def test_a_private_console_shows_nothing_without_the_token(console_config, console_checkpoint):
    from app.console.session import ConsoleSession

    session = ConsoleSession.open(console_config, None, console_checkpoint, live=True)
    with serve_console(session, policy=AccessPolicy(token=TOKEN, private=True)) as running, \
            httpx.Client(base_url=running.url, timeout=TIMEOUT_S) as http:
        for path in ("/api/state", "/api/health", "/api/estimate", "/docs", "/openapi.json", "/viser/",
                     "/assets/app.js", "/api/ingest/status", "/api/whoami"):
            assert http.get(path).status_code == 401, path
        page = http.get("/", follow_redirects=True)  # a browser is sent to the login form
        assert page.url.path == "/login" and 'name="token"' in page.text

        async def refused(path: str) -> int:
            with pytest.raises(websockets.InvalidStatus) as err:
                async with websockets.connect(ws(running, path)):
                    pass
            return err.value.response.status_code

        for path in ("/api/stream", "/viser", "/api/ingest"):
            assert asyncio.run(refused(path)) == 403, path
        page = http.get("/login", params={"token": TOKEN}, follow_redirects=True)  # → the page, with the cookie
        assert page.status_code == 200 and "<html" in page.text.lower()
        assert http.get("/api/state").json()["live"] is True

        async def stream_with_cookie() -> dict:
            headers = {"Cookie": f"{COOKIE_NAME}={TOKEN}"}
            async with websockets.connect(ws(running, "/api/stream"), additional_headers=headers) as c:
                return json.loads(await asyncio.wait_for(c.recv(), 30))

        assert asyncio.run(stream_with_cookie())["live"] is True


def test_log_paths_stay_inside_the_data_root(rooted):
    with httpx.Client(base_url=rooted.url, timeout=TIMEOUT_S) as http:
        listed = [e["path"] for e in http.get("/api/logs").json()["logs"]]
        assert listed == ["route_00"]  # the symlink out is not listed
        for path in ("../outside/route_01", str(rooted.session.data_root.parent / "outside" / "route_01"), "escape",
                     "route_00/../../outside/route_01"):
            response = http.post("/api/log", json={"path": path})
            assert response.status_code == 400 and "outside the data root" in response.json()["detail"], path
        for path, code in (("route_00/metadata.yaml", 400), ("a\x00b", 400), ("x" * 5000, 400), ("", 400),
                           ("%2e%2e/outside", 404)):
            assert http.post("/api/log", json={"path": path}).status_code == code, path
        assert http.post("/api/log", json={"path": "route_00"}).status_code == 200
        assert http.get("/api/health").json()["worker_alive"]


def test_requests_and_messages_have_size_limits(rooted, guarded):
    with httpx.Client(base_url=rooted.url, timeout=TIMEOUT_S) as http:
        big = b'{"x": 1, "pad": "' + b"x" * MAX_BODY_BYTES + b'"}'
        response = http.post("/api/init", content=big, headers={"content-type": "application/json"})
        assert response.status_code == 413
        chunked = http.put("/api/params", content=iter([b"{" + b" " * 65536] * 20),  # no Content-Length
                           headers={"content-type": "application/json"})
        assert chunked.status_code == 413
        assert http.put("/api/params", json={"tau_s": 0.5}).status_code == 200

    async def stream_message() -> int:
        async with websockets.connect(ws(rooted, "/api/stream")) as c:
            await c.recv()
            await c.send("x" * 10_000)
            with pytest.raises(websockets.ConnectionClosed) as closed:
                while True:
                    await asyncio.wait_for(c.recv(), 30)
            return closed.value.rcvd.code

    assert asyncio.run(stream_message()) == 1009
    from websockets.sync.client import connect

    headers = {"Authorization": f"Bearer {TOKEN}"}
    with connect(ws(guarded, "/api/ingest"), additional_headers=headers, max_size=None) as c:
        assert json.loads(c.recv(timeout=30))["max_message_bytes"] == INGEST_MAX_MESSAGE_BYTES
        c.send(b"\x00\x00\x00\x02{}" + b"\x00" * (INGEST_MAX_MESSAGE_BYTES + 1024))  # over the ingest limit
        c.send('{"v": 1, "type": "status_request", "seq": 7}')
        replies = [json.loads(c.recv(timeout=30)) for _ in range(2)]
        status = next(r for r in replies if r.get("seq") == 7)
        assert status["rejected"] == {"message.too_large": 1}  # refused and counted; the link stays up
    with connect(ws(guarded, "/api/ingest"), additional_headers=headers, max_size=None) as c:
        c.recv(timeout=30)
        c.send(b"\x00" * (INGEST_MAX_MESSAGE_BYTES + (1 << 20)))  # over uvicorn's ws_max_size as well
        with pytest.raises(websockets.ConnectionClosed) as closed:
            c.recv(timeout=30)
        assert closed.value.rcvd.code == 1009


def test_no_cors_and_no_foreign_host(rooted):
    with httpx.Client(base_url=rooted.url, timeout=TIMEOUT_S) as http:
        preflight = http.options("/api/init", headers={"Origin": "http://evil.example",
                                                       "Access-Control-Request-Method": "POST"})
        assert "access-control-allow-origin" not in preflight.headers and preflight.status_code in (401, 403, 405)
        simple = http.get("/api/state", headers={"Origin": "http://evil.example"})
        assert simple.status_code == 200 and "access-control-allow-origin" not in simple.headers
        # Without a token, only a loopback Host: a DNS-rebinding page cannot reach the console.
        rebound = http.get("/api/state", headers={"Host": "evil.example"})
        assert rebound.status_code == 403 and "loopback host" in rebound.json()["detail"]
        assert http.post("/api/reset", headers={"Origin": "http://evil.example"}).status_code == 403

    async def foreign_websocket() -> int:
        with pytest.raises(websockets.InvalidStatus) as err:
            async with websockets.connect(ws(rooted, "/api/stream"), origin="http://evil.example"):
                pass
        return err.value.response.status_code

    assert asyncio.run(foreign_websocket()) == 403
