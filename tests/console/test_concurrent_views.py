"""Map views that connect at the same instant: every one gets its own view (View folder, lag probe,
overlay updates). Real browsers (Debian's Chromium, headless, software WebGL) driven by Playwright,
against a real console on loopback (`console_server`).

viser runs a connect handler per browser on its thread pool, so browsers that connect together build
their views on several threads at once (issue 15, item 2: a shared GUI folder entered as a context on
two threads at once lost a browser its whole view). Eight map views are opened at the same instant
(each page navigates on a timer aimed at one wall-clock moment), five times over.
"""

from __future__ import annotations

import time

from app.console.commands import Initialise, StepForward

from .conftest import BROWSER_TESTS, poll

TIMEOUT_S = 90.0
VIEWS = 8
ROUNDS = 5
VIEWPORT = {"width": 480, "height": 360}  # small: eight pages share two cores' software WebGL

pytestmark = BROWSER_TESTS


def _open_together(browser, url: str, count: int) -> list:
    """`count` pages (one browser context each) that all navigate to `url` at the same wall-clock moment."""
    contexts = [browser.new_context(viewport=VIEWPORT) for _ in range(count)]
    pages = [context.new_page() for context in contexts]
    at_ms = time.time() * 1000.0 + 1500.0  # far enough ahead for every timer to be set
    for page in pages:
        page.evaluate("([url, at]) => setTimeout(() => { location.href = url; }, Math.max(0, at - Date.now()))",
                      [url, at_ms])
    return contexts


def _status_version(page) -> int | None:
    """The snapshot version the page's link readout names (the update that carried it carried the overlays)."""
    marker = page.locator("[data-bevpf-version]")
    if not marker.count():
        return None
    value = marker.first.get_attribute("data-bevpf-version")
    return int(value) if value else None


def test_map_views_that_connect_at_the_same_instant_each_get_their_view_and_its_updates(browser, console_server):
    session, scene, viser_server = console_server.session, console_server.scene, console_server.viser_server
    session.submit(Initialise(tuple(float(v) for v in session.snapshot().frame.gt_pose_utm))).result(TIMEOUT_S)
    for round_index in range(ROUNDS):
        before = set(viser_server.get_clients())
        contexts = _open_together(browser, console_server.url + "/viser/", VIEWS)
        try:
            poll(lambda before=before: len(set(viser_server.get_clients()) - before) >= VIEWS,
                  f"round {round_index}: {VIEWS} map views to connect", timeout_s=TIMEOUT_S)
            new = set(viser_server.get_clients()) - before
            # Every browser gets its view; a connect handler that failed never lists one.
            poll(lambda new=new: new <= set(scene.views), f"round {round_index}: a view for each of {sorted(new)} "
                  f"(have {sorted(set(scene.views) & new)})", timeout_s=30.0)
            views = [scene.view(client_id) for client_id in sorted(new)]
            assert all(view is not None and view.gui for view in views), f"round {round_index}: a view without widgets"
            pages = [context.pages[0] for context in contexts]
            for page in pages:  # its View folder's controls, in the browser
                page.get_by_text("Map updates /s").first.wait_for(timeout=TIMEOUT_S * 1000)
                page.get_by_text("Follow robot").first.wait_for(timeout=TIMEOUT_S * 1000)

            snapshot = session.submit(StepForward()).result(TIMEOUT_S)  # the overlays change …
            for i, (page, view) in enumerate(zip(pages, views)):  # … and every view shows the change
                poll(lambda view=view, v=snapshot.version: view.drawn_version is not None and view.drawn_version >= v,
                      f"round {round_index}, view {i}: version {snapshot.version} drawn", timeout_s=TIMEOUT_S)
                poll(lambda page=page, v=snapshot.version: (_status_version(page) or -1) >= v,
                      f"round {round_index}, view {i}: version {snapshot.version} in the browser", timeout_s=TIMEOUT_S)
                assert view.link.probes >= 1, f"round {round_index}, view {i}: no lag probe answered"
        finally:
            for context in contexts:
                context.close()
        poll(lambda new=new: not (set(scene.views) & new), f"round {round_index}: the views to go", timeout_s=TIMEOUT_S)
