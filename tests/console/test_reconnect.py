"""The operator page over a link that drops: a real console (`console_server`), a real browser (Debian's
Chromium through Playwright), and between them a TCP forwarder on loopback that the test stops — every
connection through it closed, new ones refused, as when the robot's Wi-Fi goes — and restarts.

While the link is down the page says so at once and refuses control actions with a message; after a
10 s cut during which the session moved on (steps, a parameter), the page is back in sync within 3 s of
the link's return, from one state snapshot (nothing replayed frame by frame), and its map view
reconnects. Screenshots: `artifacts/screenshots/reconnect_down.png`, `reconnect_back.png`.
"""

from __future__ import annotations

import socket
import threading
import time
from urllib.parse import urlsplit

import httpx

from .conftest import BROWSER_TESTS, SCREENSHOTS, poll, reset_console

TIMEOUT_S = 60.0
CUT_S = 10.0
RESYNC_TARGET_S = 3.0

pytestmark = BROWSER_TESTS


class LinkProxy:
    """A TCP forwarder 127.0.0.1:`port` → `target_port`: the browser's link to the console.

    `cut()` closes the listening socket and every connection through it; `restore()` listens again on
    the same port.
    """

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            self.port = probe.getsockname()[1]
        self._lock = threading.Lock()
        self._sockets: set[socket.socket] = set()
        self._listener: socket.socket | None = None

    def restore(self) -> None:
        listener = socket.create_server(("127.0.0.1", self.port))  # SO_REUSEADDR: the port again at once
        listener.settimeout(0.1)
        self._listener = listener
        threading.Thread(target=self._accept, args=(listener,), daemon=True).start()

    def cut(self) -> None:
        listener, self._listener = self._listener, None
        if listener is not None:
            listener.close()
        with self._lock:
            sockets, self._sockets = self._sockets, set()
        for sock in sockets:
            _close(sock)

    def _accept(self, listener: socket.socket) -> None:
        while self._listener is listener:
            try:
                browser_side, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:  # closed by cut()
                return
            try:
                console_side = socket.create_connection(("127.0.0.1", self.target_port))
            except OSError:
                _close(browser_side)
                continue
            with self._lock:
                self._sockets |= {browser_side, console_side}
            for a, b in ((browser_side, console_side), (console_side, browser_side)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, source: socket.socket, sink: socket.socket) -> None:
        try:
            while data := source.recv(65536):
                sink.sendall(data)
        except OSError:
            pass
        for sock in (source, sink):
            _close(sock)
            with self._lock:
                self._sockets.discard(sock)


def _close(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    sock.close()


def test_after_a_link_cut_the_page_resyncs_from_one_snapshot(browser, console_server):
    http = httpx.Client(base_url=console_server.url, timeout=TIMEOUT_S)  # the test's own way in: never cut
    reset_console(http)
    gt = http.get("/api/state").json()["gt"]
    http.post("/api/init", json={"x": gt["x"], "y": gt["y"], "theta": gt["theta"]}).raise_for_status()
    proxy = LinkProxy(urlsplit(console_server.url).port)
    proxy.restore()
    context = browser.new_context(viewport={"width": 1600, "height": 1000})
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    # Every state the page receives after the cut: stream messages on new sockets, GET /api/state answers.
    received: list[str] = []
    cut_done = threading.Event()

    def on_websocket(ws) -> None:
        if "/api/stream" in ws.url and cut_done.is_set():
            ws.on("framereceived", lambda payload: received.append(f"stream {len(payload)} B"))

    page.on("websocket", on_websocket)
    page.on("response", lambda r: received.append("GET /api/state")
            if cut_done.is_set() and urlsplit(r.url).path == "/api/state" else None)
    try:
        viser = console_server.viser_server
        before = set(viser.get_clients())
        page.goto(f"http://127.0.0.1:{proxy.port}/")
        poll(lambda: set(viser.get_clients()) - before, "the map view to connect")
        version = http.get("/api/state").json()["version"]
        poll(lambda: int(page.evaluate("document.body.dataset.stateVersion || -1")) >= version, "the first state")
        assert page.locator("#conn").get_attribute("class") == "conn live"
        map_clients = set(viser.get_clients())

        proxy.cut()
        cut_at = time.monotonic()
        cut_done.set()
        poll(lambda: page.locator("#link-banner").is_visible(), "the page to say the link is down", timeout_s=3.0)
        assert time.monotonic() - cut_at < 3.0
        assert "lost" in page.locator("#link-banner").inner_text()
        assert "stale" in page.locator("#health").get_attribute("class")
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(SCREENSHOTS / "reconnect_down.png"))
        # A control action while the link is down is refused with a message, and never sent later.
        page.click("#btn-step")
        poll(lambda: "Not sent" in page.locator("#toast").inner_text(), "the refusal", timeout_s=5.0)
        # Meanwhile the session moves on (from the robot's side of the link).
        for _ in range(3):
            http.post("/api/step").raise_for_status()
        http.put("/api/params", json={"tau_s": 0.5}).raise_for_status()
        now = http.get("/api/state").json()
        assert now["frame_index"] == 3
        time.sleep(max(0.0, CUT_S - (time.monotonic() - cut_at)))

        proxy.restore()
        back_at = time.monotonic()

        def in_sync() -> bool:
            return (int(page.evaluate("document.body.dataset.stateVersion || -1")) == now["version"]
                    and page.locator("#ro-frame").inner_text().startswith("3 /")
                    and page.locator("#value-tau_s").input_value() == "0.5"
                    and not page.evaluate("document.body.classList.contains('link-down')"))

        poll(in_sync, "the page to resynchronise", timeout_s=10.0, interval_s=0.02)
        took = time.monotonic() - back_at
        page.screenshot(path=str(SCREENSHOTS / "reconnect_back.png"))
        assert took <= RESYNC_TARGET_S, f"back in sync {took:.2f} s after the link returned"
        assert "Back online" in page.locator("#link-banner").inner_text()
        assert page.locator("#conn").get_attribute("class") == "conn live"
        # The plots and the changed-parameter marks come back too (fetched once, not replayed per frame).
        poll(lambda: page.locator("#plot-ess-value").inner_text() == f"{now['ess']:.0f}", "the plots", timeout_s=5.0)
        poll(lambda: page.locator("#params-changed").is_visible(), "the 'changed' badge", timeout_s=5.0)
        time.sleep(1.0)  # anything else that would arrive
        states = [r for r in received if r.startswith(("stream", "GET /api/state"))]
        assert len(states) == 1, f"states the page received after the cut: {states}"
        assert http.get("/api/state").json()["frame_index"] == 3  # the refused step was never sent
        # The map view reconnects (by itself, or reloaded by the page) and is drawn by the console again.
        poll(lambda: set(viser.get_clients()) - map_clients, "the map view to reconnect", timeout_s=20.0)
        assert not errors, f"errors in the page: {errors}"
    finally:
        context.close()
        proxy.cut()
        http.close()
