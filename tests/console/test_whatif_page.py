"""What-if tuning from the operator page, in a real browser (Debian's Chromium, headless, through Playwright)
against a real console on loopback (`console_server`), at a desktop's size and a phone's (the card in the
Controls drawer, the plots in theirs).

The page initialises and steps a few frames, a τ_s is typed into the What-if card and the what-if run from
there: the button disables itself while it runs, the result line shows both ATEs over the run's frames and
the winner, the ESS and error plots overlay the what-if's curves (the canvases' `data-whatif-points`) with
a legend, fetched once per what-if (not on every state); "Export winner" downloads the winner's filter YAML,
"Apply what-if" makes its parameters the live ones (desktop), "Clear" drops it and its curves.
Screenshots: `artifacts/screenshots/whatif_desktop.png`, `whatif_phone.png` (and `whatif_phone_plots.png`).
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import httpx
import pytest
import yaml

from .conftest import BROWSER_TESTS, SCREENSHOTS, poll, reset_console

TIMEOUT_S = 60.0
STEPS = 4

LAYOUTS = {
    # name: (viewport, touch)
    "desktop": ({"width": 1600, "height": 1000}, False),
    "phone": ({"width": 390, "height": 844}, True),
}

pytestmark = BROWSER_TESTS


@pytest.fixture
def http(console_server):
    """An HTTP client on the console, reset to a known state (no what-if, the config's parameters, frame 0)."""
    with httpx.Client(base_url=console_server.url, timeout=TIMEOUT_S) as client:
        reset_console(client, whatif=True)
        yield client
        client.post("/api/params/reset")
        client.delete("/api/whatif")


def open_page(browser, console_server, layout: str):
    """A browser context at `layout`'s size with the page loaded: (context, page); page errors in `page.errors`."""
    viewport, touch = LAYOUTS[layout]
    context = browser.new_context(viewport=viewport, has_touch=touch, is_mobile=touch, accept_downloads=True)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.errors = errors
    page.goto(console_server.url + "/")
    poll(lambda: page.evaluate("document.body.dataset.stateVersion !== undefined"), "the first state")
    page.frame_locator("#map").locator("canvas").first.wait_for(timeout=TIMEOUT_S * 1000)
    notice = page.frame_locator("#map").locator("#webgl-software-rendering button")  # viser's software-WebGL notice
    if notice.count():
        notice.first.click()
    return context, page


def open_drawer(page, name: str) -> None:
    button = page.locator(f'#dock [data-drawer="{name}"]')
    if button.get_attribute("aria-expanded") != "true":
        button.tap()
    poll(lambda: button.get_attribute("aria-expanded") == "true", f"the {name} drawer", timeout_s=5.0)
    time.sleep(0.3)  # the drawer's slide


def close_drawers(page) -> None:
    for button in page.locator('#dock [aria-expanded="true"]').all():
        button.tap()
    poll(lambda: page.locator('#dock [aria-expanded="true"]').count() == 0, "the drawers closed", timeout_s=5.0)
    time.sleep(0.3)


def whatif_points(page) -> dict[str, int]:
    return {plot: int(page.locator(f"#{plot}").get_attribute("data-whatif-points") or -1)
            for plot in ("plot-ess", "plot-error")}


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_a_what_if_runs_from_the_page_overlays_its_curves_exports_the_winner_and_clears(
        browser, console_server, http, layout):
    phone = layout == "phone"
    context, page = open_page(browser, console_server, layout)
    whatif_gets: list[str] = []
    page.on("request", lambda r: whatif_gets.append(r.url) if r.method == "GET" and "/api/whatif" in r.url else None)
    try:
        # Initialise at the ground truth and step a few frames, from the page.
        gt = http.get("/api/state").json()["gt"]
        if phone:
            open_drawer(page, "controls")
        assert page.locator("#btn-whatif").is_disabled()  # nothing to run a what-if over yet
        page.fill("#init-x", f"{gt['x']:.2f}")
        page.fill("#init-y", f"{gt['y']:.2f}")
        page.fill("#init-theta", f"{gt['theta'] * 180 / 3.141592653589793:.1f}")
        page.locator("#btn-init").click()
        poll(lambda: http.get("/api/state").json()["frame_index"] == 0, "the initialisation")
        if phone:
            close_drawers(page)  # the transport is under the drawer's scrim
        for i in range(1, STEPS + 1):
            poll(lambda: page.locator("#btn-step").is_enabled(), "the step button")
            page.locator("#btn-step").click()
            poll(lambda i=i: http.get("/api/state").json()["frame_index"] == i, f"frame {i}")
        state = http.get("/api/state").json()
        tau = state["params"]["tau_s"]
        poll(lambda: page.evaluate("Number(document.body.dataset.stateVersion)") >= state["version"], "the state")
        assert whatif_points(page) == {"plot-ess": 0, "plot-error": 0}
        assert page.locator("#plot-error-key").is_hidden()

        # The card: prefilled from the live values; τ_s typed; run from the page.
        if phone:
            open_drawer(page, "controls")
        card = page.locator("#whatif-card")
        card.scroll_into_view_if_needed()
        assert float(page.input_value("#whatif-tau_s")) == pytest.approx(tau, rel=1e-3)
        assert int(page.input_value("#whatif-num_particles")) == state["num_particles"]
        assert page.locator("#btn-whatif").is_enabled()
        assert page.locator("#btn-whatif-export").get_attribute("aria-disabled") == "true"
        new_tau = round(tau * 4, 6)
        page.fill("#whatif-tau_s", str(new_tau))
        assert "edited" in page.locator("#whatif-tau_s").get_attribute("class")

        held = []  # the POST held back a moment: the button shows that it runs, and is disabled meanwhile
        page.route("**/api/whatif", lambda route: held.append(route) if route.request.method == "POST"
                   else route.continue_())
        page.locator("#btn-whatif").click()
        poll(lambda: bool(page.evaluate("1") and held), "the what-if request", timeout_s=10.0)
        assert page.locator("#btn-whatif").is_disabled()
        assert page.locator("#btn-whatif").inner_text().startswith("Running")
        assert held[0].request.post_data_json == {"values": {"tau_s": new_tau}}  # only what differs from live
        held[0].continue_()
        summary = poll(lambda: http.get("/api/state").json()["whatif"], "the what-if in the console")
        poll(lambda: page.locator("#btn-whatif").is_enabled(), "the run button back", timeout_s=30.0)
        page.unroute("**/api/whatif")
        assert summary["changed"] == {"tau_s": new_tau}
        assert (summary["first_frame"], summary["last_frame"]) == (0, STEPS)
        assert summary["winner"] in ("whatif", "current")

        # The result line: both ATEs over the frames, the winner highlighted.
        result = page.locator("#whatif-result")
        poll(lambda: result.is_visible() and "ATE" in result.inner_text(), "the result line", timeout_s=10.0)
        text = result.inner_text()
        assert f"frames 0–{STEPS}" in text and "τ_s" in text
        shown = {name: float(re.fullmatch(rf"{name} (\d+\.\d+) m", page.locator(f"#{id_}").inner_text()).group(1))
                 for name, id_ in (("what-if", "whatif-ate"), ("current", "whatif-current-ate"))}
        assert shown["what-if"] == pytest.approx(summary["ate_m"], abs=0.005)
        assert shown["current"] == pytest.approx(summary["current_ate_m"], abs=0.005)
        assert f"τ_s {tau:g} → {new_tau:g}" in text
        assert result.get_attribute("data-winner") == summary["winner"]
        winner_id = "#whatif-ate" if summary["winner"] == "whatif" else "#whatif-current-ate"
        loser_id = "#whatif-current-ate" if summary["winner"] == "whatif" else "#whatif-ate"
        assert "winner" in page.locator(winner_id).get_attribute("class")
        assert "winner" not in page.locator(loser_id).get_attribute("class")
        assert ("The what-if wins" if summary["winner"] == "whatif" else "The current parameters win") in text
        assert page.locator("#whatif-badge").is_visible()

        # The plots: the what-if's ESS and error over the current run's, one point per frame, with a legend.
        run = http.get("/api/whatif").json()
        frames = len(run["frames"])
        assert frames == STEPS + 1
        poll(lambda: whatif_points(page) == {"plot-ess": frames, "plot-error": frames}, "the what-if curves",
              timeout_s=10.0)
        assert len(whatif_gets) == 1, whatif_gets  # fetched once, when the state's `whatif` appeared
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        if phone:
            page.screenshot(path=str(SCREENSHOTS / "whatif_phone.png"))
            open_drawer(page, "plots")
            time.sleep(0.3)
            page.screenshot(path=str(SCREENSHOTS / "whatif_phone_plots.png"))
        for plot in ("plot-ess", "plot-error"):
            assert page.locator(f"#{plot}-key").is_visible()
            assert page.locator(f"#{plot}").bounding_box()["width"] > 100
        # Teal pixels on the error plot's canvas: the what-if's curve is drawn.
        teal = page.evaluate("""() => { const c = document.getElementById('plot-error');
          const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n = 0;
          for (let i = 0; i < d.length; i += 4) if (Math.abs(d[i] - 45) < 30 && Math.abs(d[i + 1] - 212) < 30
            && Math.abs(d[i + 2] - 191) < 30) n++; return n; }""")
        assert teal > 20, teal
        if not phone:
            page.screenshot(path=str(SCREENSHOTS / "whatif_desktop.png"))

        # Another state (one more step) does not fetch the what-if again; its curves stay.
        if phone:
            close_drawers(page)
        page.locator("#btn-step").click()
        poll(lambda: http.get("/api/state").json()["frame_index"] == STEPS + 1, "one more frame")
        version = http.get("/api/state").json()["version"]
        poll(lambda: page.evaluate("Number(document.body.dataset.stateVersion)") >= version, "the state")
        assert len(whatif_gets) == 1, whatif_gets
        assert whatif_points(page) == {"plot-ess": frames, "plot-error": frames}

        # Export the winner: the downloaded filter YAML has the winner's τ_s.
        if phone:
            open_drawer(page, "controls")
        page.locator("#btn-whatif-export").scroll_into_view_if_needed()
        with page.expect_download() as download:
            page.locator("#btn-whatif-export").click()
        exported = yaml.safe_load(Path(download.value.path()).read_text())
        assert exported["tau_s"] == pytest.approx(new_tau if summary["winner"] == "whatif" else tau)

        if not phone:  # Apply: the what-if's parameters become the live ones
            page.locator("#btn-whatif-apply").click()
            poll(lambda: http.get("/api/params").json()["params"]["tau_s"] == pytest.approx(new_tau), "the apply")
            poll(lambda: "edited" not in page.locator("#whatif-tau_s").get_attribute("class"), "the card refilled",
                  timeout_s=5.0)
            assert float(page.input_value("#whatif-tau_s")) == pytest.approx(new_tau)

        # Clear: the what-if and its curves are gone.
        page.locator("#btn-whatif-clear").click()
        poll(lambda: http.get("/api/state").json()["whatif"] is None, "the what-if cleared")
        poll(lambda: whatif_points(page) == {"plot-ess": 0, "plot-error": 0}, "the curves removed", timeout_s=10.0)
        assert page.locator("#whatif-result").is_hidden()
        assert page.locator("#plot-error-key").is_hidden() and page.locator("#plot-ess-key").is_hidden()
        assert page.locator("#btn-whatif-export").get_attribute("aria-disabled") == "true"
        assert page.locator("#btn-whatif-clear").is_disabled() and page.locator("#btn-whatif-apply").is_disabled()
        assert http.get("/api/whatif").status_code == 404
        assert page.evaluate("document.documentElement.scrollWidth") <= LAYOUTS[layout][0]["width"]
        assert not page.errors, f"errors in the page: {page.errors}"
    finally:
        context.close()
