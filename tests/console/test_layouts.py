"""The operator page at a desktop's, a tablet's and a phone's size, in a real browser (Debian's Chromium,
headless, software WebGL, through Playwright) against a real console on loopback (`console_server`).

At each size: the map is visible and covers at least a set share of the viewport, nothing overflows
horizontally, the top bar's items do not overlap, and on the phone the map, the estimate, the health
badge, the status and the camera are all in view without scrolling; the drawers (controls, panels,
plots) open over the map. On the phone (touch emulation) a touch press-drag with "2D Pose Estimate"
initialises the pose within the mouse drag's tolerances (tests/console/test_browser.py), and a pinch
zooms the map. Screenshots: `artifacts/screenshots/layout_<size>*.png`.
"""

from __future__ import annotations

import math
import time

import httpx
import numpy as np
import pytest

from app.console.scene import ground_to_screen, meters_per_pixel

from .conftest import BROWSER_TESTS, SCREENSHOTS, poll, reset_console

TIMEOUT_S = 60.0

LAYOUTS = {
    # name: (viewport, touch, the least share of the viewport the map must cover)
    "desktop": ({"width": 1600, "height": 1000}, False, 0.38),
    "tablet": ({"width": 1024, "height": 768}, True, 0.55),
    "phone": ({"width": 390, "height": 844}, True, 0.55),
}

pytestmark = BROWSER_TESTS


@pytest.fixture
def http(console_server):
    """An HTTP client on the console, reset to a known state and initialised at frame 0's ground truth."""
    with httpx.Client(base_url=console_server.url, timeout=TIMEOUT_S) as client:
        reset_console(client)
        yield client


def open_page(browser, console_server, layout: str):
    """A browser context at `layout`'s size, the page loaded and its map view connected: (context, page, client)."""
    viewport, touch, _ = LAYOUTS[layout]
    context = browser.new_context(viewport=viewport, has_touch=touch, is_mobile=touch)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.errors = errors
    before = set(console_server.viser_server.get_clients())
    page.goto(console_server.url + "/")
    page.frame_locator("#map").locator("canvas").first.wait_for(timeout=TIMEOUT_S * 1000)

    def new_client():
        fresh = [c for i, c in console_server.viser_server.get_clients().items() if i not in before]
        return fresh[-1] if fresh else None

    client = poll(new_client, "the map view to connect")
    poll(lambda: _camera_ready(client), "the map view's camera")
    notice = page.frame_locator("#map").locator("#webgl-software-rendering button")  # viser's software-WebGL notice
    if notice.count():
        notice.first.click()
    return context, page, client


def _camera_ready(client) -> bool:
    try:
        return client.camera.image_height > 0
    except AssertionError:  # viser has not received this browser's camera yet
        return False


def fit_and_settle(console_server, client) -> None:
    """The whole map top-down in this browser, its camera settled on that view."""
    console_server.scene.fit_map(client)

    def settled():
        first = np.array(client.camera.position)
        time.sleep(0.3)
        second = np.array(client.camera.position)
        return np.allclose(first, second, atol=1e-6) and np.allclose(client.camera.look_at, 0.0, atol=1e-3)

    poll(settled, "the top-down view", timeout_s=20.0)


GEOMETRY_JS = """() => {
  const W = innerWidth, H = innerHeight;
  const box = (el) => { const r = el.getBoundingClientRect(); return [r.left, r.top, r.right, r.bottom]; };
  const shown = (el) => { const r = el.getBoundingClientRect(); const st = getComputedStyle(el);
    return r.width > 0 && r.height > 0 && st.visibility !== 'hidden' && st.display !== 'none'; };
  const overflow = [...document.querySelectorAll('body *')].filter((el) => shown(el)
      && el.getBoundingClientRect().right > W + 1 && !el.closest('.sidebar, .toast'))
    .map((el) => `${el.tagName.toLowerCase()}#${el.id}.${el.className} right=${el.getBoundingClientRect().right}`);
  const bar = [...document.querySelectorAll('.topbar .brand, .topbar .readout, .topbar .health, .topbar .status > *')]
    .filter(shown).map((el) => [el.id || el.className, box(el)]);
  const ids = ['map', 'health', 'status-pill', 'glance', 'panel-rgb', 'seek-slider', 'btn-play'];
  return { W, H, scrollW: document.documentElement.scrollWidth, scrollH: document.documentElement.scrollHeight,
           overflow, bar, boxes: Object.fromEntries(ids.map((id) => [id, shown(document.getElementById(id))
             ? box(document.getElementById(id)) : null])) };
}"""


def visible_share(rect, width: float, height: float) -> float:
    """The share of the viewport a [left, top, right, bottom] box covers (clipped to the viewport)."""
    left, top, right, bottom = rect
    return max(0.0, min(right, width) - max(left, 0.0)) * max(0.0, min(bottom, height) - max(top, 0.0)) / (width * height)


def inside(rect, width: float, height: float) -> bool:
    return rect is not None and rect[0] >= -0.5 and rect[1] >= -0.5 and rect[2] <= width + 0.5 and rect[3] <= height + 0.5


def overlapping(items) -> list[tuple[str, str]]:
    """Pairs of the top bar's items whose boxes overlap."""
    pairs = []
    for i, (name_a, a) in enumerate(items):
        for name_b, b in items[i + 1:]:
            if min(a[2], b[2]) - max(a[0], b[0]) > 0.5 and min(a[3], b[3]) - max(a[1], b[1]) > 0.5:
                pairs.append((name_a, name_b))
    return pairs


# ------------------------------------------------------------------------------------------ tests


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_the_layout_is_map_first_and_fits_the_screen(browser, console_server, http, layout):
    gt = http.get("/api/state").json()["gt"]
    http.post("/api/init", json={"x": gt["x"], "y": gt["y"], "theta": gt["theta"]}).raise_for_status()
    version = http.post("/api/step").json()["version"]
    context, page, client = open_page(browser, console_server, layout)
    try:
        fit_and_settle(console_server, client)
        poll(lambda: int(page.evaluate("document.body.dataset.stateVersion || -1")) >= version, "the state")
        poll(lambda: page.evaluate("document.querySelector('#panel-rgb').naturalWidth > 0"), "the camera panel")
        time.sleep(1.0)  # the map drawn
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(SCREENSHOTS / f"layout_{layout}.png"))
        g = page.evaluate(GEOMETRY_JS)
        width, height = g["W"], g["H"]
        share = visible_share(g["boxes"]["map"], width, height)
        assert share >= LAYOUTS[layout][2], f"the map covers {share:.0%} of the {layout}'s viewport"
        assert g["scrollW"] <= width, f"the page is {g['scrollW']} px wide on a {width} px screen"
        assert not g["overflow"], f"cut off at the right edge: {g['overflow'][:5]}"
        assert not overlapping(g["bar"]), f"the top bar's items overlap: {overlapping(g['bar'])}"
        for name in ("map", "health", "status-pill", "seek-slider", "btn-play"):
            assert inside(g["boxes"][name], width, height), f"#{name} is not in view: {g['boxes'][name]}"
        assert page.locator("#health-state").inner_text() != ""
        if layout == "desktop":  # as it was: three columns, the controls, the map, the panels
            assert page.locator("#sidebar").bounding_box()["width"] == 300
            assert page.locator("#panels").bounding_box()["width"] == 452
            assert not page.locator("#dock").is_visible() and not page.locator("#glance").is_visible()
            return
        # A glance without scrolling: the estimate and the camera beside the map, the page not scrollable.
        assert g["scrollH"] <= height, f"the page scrolls: {g['scrollH']} px on a {height} px screen"
        for name in ("glance", "panel-rgb"):
            assert inside(g["boxes"][name], width, height), f"#{name} is not in view: {g['boxes'][name]}"
        est = http.get("/api/state").json()["estimate"]
        assert page.locator("#glance-e").inner_text() == f"{est['x']:.1f} m"
        assert page.locator("#glance-n").inner_text() == f"{est['y']:.1f} m"
        assert not page.locator("#sidebar").is_visible() or page.locator("#sidebar").bounding_box()["x"] < -100

        # The drawers: each opens over the map (and closes again) with its content usable.
        page.locator('#dock [data-drawer="controls"]').tap()
        page.locator("#btn-init").wait_for(state="visible")
        poll(lambda: inside(list(_box(page, "#btn-init")), width, height), "the controls drawer", timeout_s=5.0)
        page.screenshot(path=str(SCREENSHOTS / f"layout_{layout}_controls.png"))
        page.locator('#dock [data-drawer="plots"]').tap()
        poll(lambda: not page.locator("#btn-init").is_visible() or _box(page, "#sidebar")[2] <= 0,
              "the controls drawer to close", timeout_s=5.0)
        for plot in ("plot-ess", "plot-error"):
            x0, y0, x1, y1 = _box(page, f"#{plot}")
            assert x1 - x0 >= 150 and y1 - y0 >= 100 and inside([x0, y0, x1, y1], width, height), (plot, x0, y0, x1, y1)
        poll(lambda: page.locator("#plot-ess-value").inner_text() != "–", "the ESS plot's readout", timeout_s=10.0)
        page.screenshot(path=str(SCREENSHOTS / f"layout_{layout}_plots.png"))
        page.locator('#dock [data-drawer="panels"]').tap()
        poll(lambda: page.evaluate("[...document.querySelectorAll('img[data-panel]')].every((img) => "
                                    "img.getClientRects().length && img.naturalWidth > 0)"), "all panels in the drawer")
        assert not page.evaluate("[...document.querySelectorAll('#plots canvas')].some((c) => c.getClientRects().length)")
        assert page.evaluate(GEOMETRY_JS)["scrollW"] <= width
        page.screenshot(path=str(SCREENSHOTS / f"layout_{layout}_panels.png"))
        page.locator('#dock [data-drawer="panels"]').tap()
        poll(lambda: not page.locator("#panel-depth").is_visible(), "the panels drawer to close", timeout_s=5.0)
        assert not page.errors, f"errors in the page: {page.errors}"
    finally:
        context.close()


def _box(page, selector: str) -> tuple[float, float, float, float]:
    b = page.locator(selector).bounding_box()
    return b["x"], b["y"], b["x"] + b["width"], b["y"] + b["height"]


def touch(cdp, kind: str, *points: tuple[float, float]) -> None:
    """One CDP touch event (real touch input: Chromium makes the pointer and touch events of it)."""
    cdp.send("Input.dispatchTouchEvent", {"type": kind, "touchPoints": [{"x": x, "y": y, "id": i}
                                                                        for i, (x, y) in enumerate(points)]})


def test_a_touch_drag_initialises_the_pose_and_a_pinch_zooms_on_a_phone(browser, console_server, http):
    context, page, client = open_page(browser, console_server, "phone")
    try:
        http.put("/api/params", json={"init_sigma_xy_m": 0.05, "init_sigma_yaw_rad": math.radians(0.5)}
                 ).raise_for_status()
        fit_and_settle(console_server, client)
        geomap = console_server.session.geomap
        gt = http.get("/api/state").json()["gt"]
        target = geomap.utm_to_local(np.array([gt["x"], gt["y"]])) + np.array([6.0, -4.0])
        yaw = math.radians(125.0)
        tip = target + 15.0 * np.array([math.cos(yaw), math.sin(yaw)])

        def to_page(xy_local):
            camera = client.camera
            uv = ground_to_screen(camera.position, camera.wxyz, camera.fov, camera.aspect, xy_local)
            box = page.frame_locator("#map").locator("canvas").first.bounding_box()
            return box["x"] + uv[0] * box["width"], box["y"] + uv[1] * box["height"]

        page.frame_locator("#map").get_by_role("button", name="2D Pose Estimate").tap()
        poll(lambda: console_server.scene.pose_tool_armed, "the pose tool to arm")
        page.frame_locator("#map").get_by_role("button", name="Drag on the map…").wait_for(timeout=10_000)
        # On a phone viser's panel is a bottom sheet over the map: a tap on its handle folds it away.
        page.frame_locator("#map").get_by_text("Connected").tap()
        poll(lambda: not page.frame_locator("#map").get_by_role("button", name="Drag on the map…").is_visible(),
              "viser's panel to fold", timeout_s=5.0)
        (x0, y0), (x1, y1) = to_page(target), to_page(tip)
        cdp = context.new_cdp_session(page)
        # The sheet folds with an animation: a press during it lands on the sheet, not on the map. A press
        # the map never saw starts no drag (no preview), so it is cancelled and made again (at most 3 times).
        for attempt in range(3):
            touch(cdp, "touchStart", (x0, y0))
            for i in range(1, 13):
                touch(cdp, "touchMove", (x0 + (x1 - x0) * i / 12, y0 + (y1 - y0) * i / 12))
                time.sleep(0.04)
            try:
                poll(lambda: console_server.scene._preview.visible, "the preview arrow", timeout_s=8.0)
                break
            except AssertionError:
                if attempt == 2:
                    raise
                touch(cdp, "touchCancel")
                time.sleep(0.5)
        page.screenshot(path=str(SCREENSHOTS / "layout_phone_touch_pose.png"))
        touch(cdp, "touchEnd")
        poll(lambda: http.get("/api/state").json()["estimate"], "the initialisation")
        s = http.get("/api/state").json()
        assert not console_server.scene.pose_tool_armed
        camera = client.camera
        m_px = meters_per_pixel(float(np.linalg.norm(camera.look_at - camera.position)), camera.fov,
                                camera.image_height)
        tolerance_m = 2.0 * m_px + 3 * 0.05  # as the mouse drag: two pixels of the view + 3σ of the spread
        estimate = np.array([s["estimate"]["x"], s["estimate"]["y"]])
        assert np.linalg.norm(estimate - geomap.local_to_utm(target)) < tolerance_m, (estimate, tolerance_m)
        assert abs(math.degrees(math.remainder(s["estimate"]["theta"] - yaw, 2 * math.pi))) < 10.0

        # A pinch (two fingers apart) zooms in: the camera comes closer to what it looks at.
        distance = float(np.linalg.norm(client.camera.look_at - client.camera.position))
        box = page.locator("#map").bounding_box()
        cx, cy = box["x"] + 0.5 * box["width"], box["y"] + 0.6 * box["height"]
        touch(cdp, "touchStart", (cx - 20, cy), (cx + 20, cy))
        for i in range(1, 11):
            touch(cdp, "touchMove", (cx - 20 - 8 * i, cy), (cx + 20 + 8 * i, cy))
            time.sleep(0.04)
        touch(cdp, "touchEnd")
        poll(lambda: float(np.linalg.norm(client.camera.look_at - client.camera.position)) < 0.9 * distance,
              "the pinch to zoom in", timeout_s=10.0)
        assert not page.errors, f"errors in the page: {page.errors}"
    finally:
        context.close()


def test_a_mark_from_the_transport_bar_shows_on_the_seek_bar_and_in_the_list(browser, console_server, http):
    gt = http.get("/api/state").json()["gt"]
    http.post("/api/init", json={"x": gt["x"], "y": gt["y"], "theta": gt["theta"]}).raise_for_status()
    for _ in range(2):
        http.post("/api/step").raise_for_status()
    for mark in http.get("/api/state").json().get("marks", []):  # an earlier test's
        http.delete(f"/api/marks/{mark['frame']}").raise_for_status()
    context, page, _ = open_page(browser, console_server, "tablet")
    try:
        poll(lambda: page.locator("#ro-frame").inner_text().startswith("2 /"), "frame 2 in the page")
        page.locator("#btn-mark").tap()
        assert page.locator("#mark-at").inner_text() == "frame 2"
        page.fill("#mark-text", "lost here, by the trees")
        page.locator('#mark-form button[type="submit"]').tap()
        marks = poll(lambda: http.get("/api/state").json()["marks"] or None, "the mark in the console")
        assert [(m["frame"], m["text"]) for m in marks] == [(2, "lost here, by the trees")]
        tick = page.locator("#seek-marks button")
        poll(lambda: tick.count() == 1, "the mark on the seek bar", timeout_s=5.0)
        assert "lost here, by the trees" in tick.get_attribute("title")
        slider, mark_box = page.locator("#seek-slider").bounding_box(), tick.bounding_box()
        frames = http.get("/api/state").json()["num_frames"]
        expected_x = slider["x"] + 6 + (slider["width"] - 12) * 2 / (frames - 1)  # the thumb's centre at frame 2
        assert abs(mark_box["x"] + mark_box["width"] / 2 - expected_x) < 3.0
        page.screenshot(path=str(SCREENSHOTS / "layout_tablet_mark.png"))
        http.post("/api/seek", json={"frame": 5}).raise_for_status()
        poll(lambda: page.locator("#ro-frame").inner_text().startswith("5 /"), "frame 5 in the page")
        tick.tap()  # a tap on the mark seeks to its frame
        poll(lambda: http.get("/api/state").json()["frame_index"] == 2, "the seek to the mark")
        page.locator('#dock [data-drawer="controls"]').tap()
        page.locator("#marks-list li").first.scroll_into_view_if_needed()
        assert "lost here, by the trees" in page.locator("#marks-list").inner_text()
        page.locator("#marks-list button.remove").tap()
        poll(lambda: not http.get("/api/state").json()["marks"], "the mark removed")
        poll(lambda: tick.count() == 0, "the tick removed", timeout_s=5.0)
        assert not page.errors, f"errors in the page: {page.errors}"
    finally:
        context.close()
