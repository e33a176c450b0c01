"""The operator page in a real browser: Debian's Chromium (headless, software WebGL) driven by Playwright,
against a real console on loopback (`console_server`).

Each test saves a screenshot to `artifacts/screenshots/<test>.png`.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import re
import time
from dataclasses import dataclass
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
import viser

from app.console.bandwidth import LINK_PROBE_KEY
from app.console.map_tiles import CameraView, OrthophotoLayer
from app.console.scene import ground_to_screen, meters_per_pixel, screen_to_ground, top_down_camera
from bevpf_core.geo import GeoMap
from bevpf_core.geo.bench_map import write_bench_map

from .conftest import BROWSER_TESTS, SCREENSHOTS, poll, reset_console

VIEWPORT = {"width": 1600, "height": 1000}
TIMEOUT_S = 60.0

pytestmark = BROWSER_TESTS


@dataclass
class Console:
    """The running console (`console_server`) and an HTTP client on its API."""

    running: Any
    http: httpx.Client

    @property
    def session(self):
        return self.running.session

    @property
    def scene(self):
        return self.running.scene

    @property
    def viser_server(self):
        return self.running.viser_server


@dataclass
class Ui:
    """The operator page in the browser, and the viser client of its map view."""

    page: Any
    client: Any


@pytest.fixture
def console(console_server):
    """The running console, reset to a known state: not initialised, the config's parameters, frame 0."""
    with httpx.Client(base_url=console_server.url, timeout=TIMEOUT_S) as http:
        reset_console(http)
        yield Console(console_server, http)


@pytest.fixture
def ui(browser, console, request):
    """The operator page, loaded, its map view connected; a screenshot and a check for page errors at the end."""
    context = browser.new_context(viewport=VIEWPORT)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    before = set(console.viser_server.get_clients())
    page.goto(console.running.url + "/")
    page.frame_locator("#map").locator("canvas").first.wait_for(timeout=TIMEOUT_S * 1000)
    client = poll(lambda: _new_client(console, before), "the map view to connect")
    poll(lambda: _camera_ready(client), "the map view's camera")
    dismiss_software_rendering_notice(page)
    yield Ui(page, client)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / f"{request.node.name}.png"))
    context.close()
    assert not errors, f"errors in the page: {errors}"


def _new_client(console, before: set[int]):
    fresh = [c for i, c in console.viser_server.get_clients().items() if i not in before]
    return fresh[-1] if fresh else None


def _camera_ready(client) -> bool:
    try:
        return client.camera.image_height > 0
    except AssertionError:  # viser has not received this browser's camera yet
        return False


def dismiss_software_rendering_notice(page) -> None:
    """viser warns about software WebGL (SwiftShader, as here) in a notice over the map panel: close it."""
    notice = page.frame_locator("#map").locator("#webgl-software-rendering button")
    if notice.count():
        notice.first.click()


def fit_and_settle(console, client) -> None:
    """Show the whole map top-down in this browser and wait until its camera reports that view."""
    console.scene.fit_map(client)

    def settled():
        camera = client.camera
        first = (np.array(camera.position), np.array(camera.look_at))
        time.sleep(0.3)
        second = (np.array(camera.position), np.array(camera.look_at))
        still = all(np.allclose(a, b, atol=1e-6) for a, b in zip(first, second))
        return still and np.allclose(second[1], 0.0, atol=1e-3) and abs(second[0][0]) < 1e-3

    poll(settled, "the top-down view", timeout_s=20.0)


def state(console) -> dict:
    response = console.http.get("/api/state")
    response.raise_for_status()
    return response.json()


def to_page(ui: Ui, xy_local: np.ndarray) -> tuple[float, float]:
    """Page coordinates (CSS px) of a map-local ground point in the browser's current view."""
    camera = ui.client.camera
    uv = ground_to_screen(camera.position, camera.wxyz, camera.fov, camera.aspect, xy_local)
    box = ui.page.frame_locator("#map").locator("canvas").first.bounding_box()
    return box["x"] + uv[0] * box["width"], box["y"] + uv[1] * box["height"]


# ------------------------------------------------------------------------------------------ tests


def test_the_page_loads_and_the_map_renders_the_orthophoto_north_up(ui, console):
    fit_and_settle(console, ui.client)
    poll(lambda: ui.page.locator("#ro-log").inner_text() == "route_00", "the log's name on the page")
    poll(lambda: ui.page.locator("#status-pill").inner_text().lower() == "idle", "the state stream")

    def view_if_textured():
        png = ui.page.frame_locator("#map").locator("canvas").first.screenshot()
        shot = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        return shot if shot.reshape(-1, 3).std(axis=0).min() > 8 else None  # not one flat colour

    shot = poll(view_if_textured, "the orthophoto in the map view", timeout_s=30.0, interval_s=0.5)

    # Where each screen pixel of the view looks at on the ground, read the orthophoto; compare it with
    # what the browser drew there, on the right part of the view (the map panel covers the top left).
    geomap = console.session.geomap
    camera = ui.client.camera
    blur = lambda image: cv2.GaussianBlur(image.astype(np.float32), (0, 0), 2.0)  # noqa: E731
    drawn, ortho = blur(shot), blur(geomap.full_raster()[0])
    height, width = shot.shape[:2]
    errors, flipped_errors = [], []
    for v in np.linspace(0.15, 0.85, 25):
        for u in np.linspace(0.55, 0.9, 15):
            xy = screen_to_ground(camera.position, camera.wxyz, camera.fov, camera.aspect, np.array([u, v]))
            col, row = geomap.local_to_pixel(xy)
            if not (4 <= col < geomap.shape[1] - 4 and 4 <= row < geomap.shape[0] - 4):
                continue
            pixel = drawn[int(v * height), int(u * width)]
            errors.append(np.abs(pixel - ortho[int(row), int(col)]).mean())
            flipped_errors.append(np.abs(pixel - ortho[geomap.shape[0] - 1 - int(row), int(col)]).mean())
    assert len(errors) > 200, "the comparison region is not on the map"
    error, flipped = float(np.median(errors)), float(np.median(flipped_errors))
    assert error < 14.0 and error < 0.6 * flipped, (error, flipped)  # north-up, in place, true colours


def test_click_and_drag_on_the_map_initialise_the_pose_like_rviz(ui, console):
    fit_and_settle(console, ui.client)
    # The spread is set in the page (the filter's init_sigma_* parameters), small so the estimate is the pose.
    ui.page.fill("#init-sigma-xy", "0.05")
    ui.page.press("#init-sigma-xy", "Tab")
    ui.page.fill("#init-sigma-yaw", "0.5")
    ui.page.press("#init-sigma-yaw", "Tab")

    def spread():
        params = console.http.get("/api/params").json()["params"]
        return params["init_sigma_xy_m"] == 0.05 and math.isclose(params["init_sigma_yaw_rad"], math.radians(0.5))

    poll(spread, "the spread set in the page")

    geomap = console.session.geomap
    gt = state(console)["gt"]
    target = geomap.utm_to_local(np.array([gt["x"], gt["y"]])) + np.array([6.0, -4.0])
    yaw = math.radians(125.0)
    tip = target + 15.0 * np.array([math.cos(yaw), math.sin(yaw)])
    x0, y0 = to_page(ui, target)
    x1, y1 = to_page(ui, tip)

    ui.page.frame_locator("#map").get_by_role("button", name="2D Pose Estimate").click()
    poll(lambda: console.scene.pose_tool_armed, "the pose tool to arm")
    # The browser has the tool's drag bindings once it shows the armed label (sent after them).
    ui.page.frame_locator("#map").get_by_role("button", name="Drag on the map…").wait_for(timeout=10_000)
    ui.page.mouse.move(x0, y0)
    ui.page.mouse.down()
    for i in range(1, 13):
        ui.page.mouse.move(x0 + (x1 - x0) * i / 12, y0 + (y1 - y0) * i / 12)
        time.sleep(0.04)
    poll(lambda: console.scene._preview.visible, "the preview arrow", timeout_s=10.0)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    ui.page.screenshot(path=str(SCREENSHOTS / "test_click_and_drag_preview.png"))
    ui.page.mouse.up()

    s = poll(lambda: (lambda s: s if s["estimate"] else None)(state(console)), "the initialisation")
    assert not console.scene.pose_tool_armed  # one gesture, like RViz
    camera = ui.client.camera
    m_px = meters_per_pixel(float(np.linalg.norm(camera.look_at - camera.position)), camera.fov, camera.image_height)
    tolerance_m = 2.0 * m_px + 3 * 0.05  # two pixels of the view (pointer rounding) + 3σ of the spread
    estimate = np.array([s["estimate"]["x"], s["estimate"]["y"]])
    assert np.linalg.norm(estimate - geomap.local_to_utm(target)) < tolerance_m, (estimate, tolerance_m)
    heading_error = math.remainder(s["estimate"]["theta"] - yaw, 2 * math.pi)
    assert abs(math.degrees(heading_error)) < 10.0
    assert s["frame_index"] == 0 and s["num_particles"] > 0

    # A plain click shows its UTM and lat/lon in the map panel.
    previous = console.scene.last_click
    ui.page.mouse.click(x1, y1)
    click = poll(lambda: console.scene.last_click is not previous and console.scene.last_click, "the click")
    assert np.linalg.norm(click.xy_utm - geomap.local_to_utm(tip)) < tolerance_m
    readout = ui.page.frame_locator("#map").get_by_text("Last click").locator("xpath=..")
    poll(lambda: f"E {click.xy_utm[0]:.2f} m" in readout.inner_text(), "the click in the map panel", timeout_s=10.0)
    assert f"{abs(click.lat_deg):.6f}°" in readout.inner_text()


def test_global_localise_in_a_radius_typed_in_the_page(ui, console):
    gt = state(console)["gt"]
    page = ui.page
    box = page.frame_locator("#map").locator("canvas").first.bounding_box()
    before = console.scene.last_click  # an earlier test's click, if any
    page.mouse.click(box["x"] + 0.7 * box["width"], box["y"] + 0.6 * box["height"])  # clear of the map panel
    click = poll(lambda: (lambda c: c if c is not None and c is not before else None)(console.scene.last_click),
                  "a click on the map")
    page.select_option("#global-region", "disc")
    assert page.locator("#global-disc").is_visible() and not page.locator("#global-box-hint").is_visible()
    centre = f"{click.xy_utm[0]:.2f}, {click.xy_utm[1]:.2f}"  # the last click prefills the centre
    poll(lambda: page.locator("#global-centre").input_value() == centre, "the centre from the click", timeout_s=5.0)
    page.fill("#global-centre", "12, 34, 56")  # not a position: the page says so, nothing is sent
    page.click("#btn-global")
    poll(lambda: "enter the centre" in page.locator("#toast").inner_text(), "the page's complaint", timeout_s=5.0)
    page.fill("#global-centre", f"{gt['x'] + 5:.2f}, {gt['y']:.2f}")
    page.fill("#global-radius", "20")
    page.click("#btn-global")
    s = poll(lambda: (lambda s: s if s["estimate"] else None)(state(console)), "the global search")
    assert f"disc of 20 m around ({gt['x'] + 5:.1f}, {gt['y']:.1f})" in s["message"]
    assert np.hypot(s["estimate"]["x"] - gt["x"] - 5, s["estimate"]["y"] - gt["y"]) <= 20.0 + 5.0
    poll(lambda: "disc of 20 m" in page.locator("#events").inner_text(), "the search in the page's events",
          timeout_s=10.0)
    page.fill("#global-radius", "-3")  # the API's 400 shows in the toast
    page.click("#btn-global")
    poll(lambda: "radius" in page.locator("#toast").inner_text(), "the API's error in the toast", timeout_s=10.0)

    page.select_option("#global-region", "box")  # Global arms the map view's Search box tool
    page.click("#btn-global")
    poll(lambda: console.scene.box_tool_armed, "the box tool to arm", timeout_s=10.0)
    page.frame_locator("#map").get_by_role("button", name="Drag a box on the map…").wait_for(timeout=10_000)
    fit_and_settle(console, ui.client)
    centre = console.session.geomap.utm_to_local(np.array([gt["x"], gt["y"]]))
    (x0, y0), (x1, y1) = to_page(ui, centre + [-15.0, 12.0]), to_page(ui, centre + [15.0, -12.0])
    page.mouse.move(x0, y0)
    page.mouse.down()
    for i in range(1, 9):
        page.mouse.move(x0 + (x1 - x0) * i / 8, y0 + (y1 - y0) * i / 8)
        time.sleep(0.04)
    page.mouse.up()
    s = poll(lambda: (lambda s: s if " box x " in (s["message"] or "") else None)(state(console)),
              "the search on the box")
    assert not console.scene.box_tool_armed
    assert np.hypot(s["estimate"]["x"] - gt["x"], s["estimate"]["y"] - gt["y"]) < 25.0


def test_step_and_seek_change_the_frame(ui, console):
    ui.page.click("#init-from-estimate")  # before initialisation: the ground truth of the cursor frame
    ui.page.click("#btn-init")
    poll(lambda: state(console)["frame_index"] == 0, "the typed initialisation")
    gt = state(console)["gt"]
    assert np.hypot(state(console)["estimate"]["x"] - gt["x"], state(console)["estimate"]["y"] - gt["y"]) < 10.0

    ui.page.click("#btn-step")
    poll(lambda: state(console)["frame_index"] == 1, "a step")
    poll(lambda: ui.page.locator("#ro-frame").inner_text().startswith("1 /"), "the frame readout")
    ui.page.click("#btn-step-back")
    poll(lambda: state(console)["frame_index"] == 0, "a step back")

    ui.page.fill("#seek-frame", "6")
    ui.page.press("#seek-frame", "Enter")
    poll(lambda: state(console)["frame_index"] == 6, "a seek by frame")
    snapshot = console.session.snapshot()
    t3 = float(snapshot.history.t[list(snapshot.history.frame).index(3)] - snapshot.log_start_s)
    ui.page.fill("#seek-time", f"{t3:.3f}")
    ui.page.press("#seek-time", "Enter")
    poll(lambda: state(console)["frame_index"] == 3, "a seek by time")
    poll(lambda: ui.page.locator("#seek-slider").input_value() == "3", "the page to show frame 3")
    # A seek with the slider, its request held back while another client's change (the speed) streams
    # a state of frame 3: the slider keeps the frame it was moved to.
    held, speed = [], state(console)["speed"]
    other = 2.0 if speed != 2.0 else 4.0
    ui.page.route("**/api/seek", held.append)
    try:
        ui.page.focus("#seek-slider")
        ui.page.keyboard.press("ArrowRight")
        poll(lambda: held, "the slider's seek request")
        console.http.post("/api/speed", json={"factor": other}).raise_for_status()
        poll(lambda: ui.page.locator("#speed").input_value() == f"{other:g}", "the other client's change on the page")
        assert ui.page.locator("#seek-slider").input_value() == "4" and state(console)["frame_index"] == 3
        held[0].continue_()
        poll(lambda: state(console)["frame_index"] == 4, "a seek with the slider")
        poll(lambda: ui.page.locator("#seek-slider").input_value() == "4", "the page to show frame 4")
    finally:
        ui.page.unroute("**/api/seek")
    console.http.post("/api/speed", json={"factor": speed}).raise_for_status()


def test_a_slider_changes_tau_s_inside_the_filter(ui, console):
    session = console.session
    before = console.http.get("/api/params").json()["params"]["tau_s"]
    ui.page.focus("#slider-tau_s")
    for _ in range(40):
        ui.page.keyboard.press("ArrowRight")
    shown = float(ui.page.locator("#value-tau_s").input_value())
    assert shown > before
    poll(lambda: console.http.get("/api/params").json()["params"]["tau_s"] == shown, "the new τ_s")
    assert session.snapshot().params.tau_s == shown
    assert session._localizer.pf.config.tau_s == shown  # the filter that steps uses it
    assert "tau_s" in console.http.get("/api/params").json()["changed"]
    poll(lambda: ui.page.locator("#params-changed").is_visible(), "the 'changed' badge")

    ui.page.fill("#value-num_particles", "48")
    ui.page.press("#value-num_particles", "Enter")
    poll(lambda: session._localizer.pf.config.num_particles == 48, "the particle count")


def test_the_panels_show_images_of_the_current_frame(ui, console):
    gt = state(console)["gt"]
    console.http.post("/api/init", json={"x": gt["x"], "y": gt["y"], "theta": gt["theta"]}).raise_for_status()
    version = console.http.post("/api/step").json()["version"]

    def loaded():
        return ui.page.evaluate(
            """(version) => [...document.querySelectorAll('img[data-panel]')].every(
                   (img) => img.complete && img.naturalWidth > 0 && Number(img.dataset.shown) >= version)""",
            version,
        )

    poll(loaded, "the panels of the current frame")
    stats = ui.page.evaluate(
        """() => [...document.querySelectorAll('img[data-panel]')].map((img) => {
               const canvas = document.createElement('canvas');
               canvas.width = img.naturalWidth; canvas.height = img.naturalHeight;
               const ctx = canvas.getContext('2d');
               ctx.drawImage(img, 0, 0);
               const data = ctx.getImageData(0, 0, canvas.width, canvas.height).data;
               const seen = new Set();
               for (let i = 0; i < data.length; i += 4 * 7) seen.add((data[i] << 16) | (data[i + 1] << 8) | data[i + 2]);
               return [img.dataset.panel, img.naturalWidth, img.naturalHeight, seen.size];
           })"""
    )
    assert sorted(name for name, *_ in stats) == sorted(["rgb", "depth", "bev_c", "bev_g", "aerial_f", "likelihood"])
    for name, width, height, colours in stats:
        assert width == 288 and height > 150, (name, width, height)
        assert colours > 50, f"panel {name} is (nearly) uniform: {colours} colours"


def test_panel_rates_plots_from_the_stream_and_the_link_card(ui, console):
    page = ui.page
    history_fetches: list[str] = []
    page.on("request", lambda request: history_fetches.append(request.url) if "/api/history" in request.url else None)
    page.select_option('select[aria-label="rgb refresh rate"]', "0")  # the camera panel off
    assert json.loads(page.evaluate("localStorage.getItem('bevpf.panel_rates')"))["rgb"] == 0
    assert page.locator("#panels figure.panel.paused").count() == 1
    gt = state(console)["gt"]
    console.http.post("/api/init", json={"x": gt["x"], "y": gt["y"], "theta": gt["theta"]}).raise_for_status()
    poll(lambda: page.locator("#ro-frame").inner_text().startswith("0 /"), "the initialisation in the page")
    time.sleep(1.0)  # the plots' first fetch of /api/history (a new initialisation)
    rgb_shown = page.evaluate("document.querySelector('#panel-rgb').dataset.shown")
    fetches = len(history_fetches)
    for k in range(1, 4):
        s = console.http.post("/api/step").json()
        poll(lambda k=k: page.locator("#ro-frame").inner_text().startswith(f"{k} /"), f"frame {k} in the page")
    # The plots grew from the stream: no /api/history fetch for frames that follow each other.
    poll(lambda: page.locator("#plot-ess-value").inner_text() == f"{s['ess']:.0f}", "the ESS plot's readout")
    assert len(history_fetches) == fetches, history_fetches

    def panel_version(name: str) -> int:
        return int(page.evaluate(f"document.querySelector('#panel-{name}').dataset.shown || -1"))

    poll(lambda: panel_version("depth") >= s["version"], "the depth panel (0.5/s) to show the last frame")
    assert page.evaluate("document.querySelector('#panel-rgb').dataset.shown") == rgb_shown  # off: not reloaded

    # The link card: bytes received, the API's round trip, and the map view's link (posted by its iframe).
    poll(lambda: re.fullmatch(r"\d+ ms", page.locator("#link-rtt").inner_text()), "the API round trip")
    poll(lambda: page.locator("#link-map").inner_text().startswith("lag "), "the map view's report")
    assert float(page.locator("#link-received").inner_text().split()[0]) > 0


def test_a_slow_link_shows_link_degraded(ui, console):
    page = ui.page
    poll(lambda: page.locator("#link-rtt").inner_text() != "–", "the first round trip")
    # The map view's link, degraded as its own probe measures it, reaches the page's badge (postMessage).
    view = console.scene.view(ui.client.client_id)
    thresholds = view.link.degraded_rtt_s, view.link.recovered_rtt_s
    view.link.degraded_rtt_s, view.link.recovered_rtt_s = 1e-6, 5e-7  # any round trip is "slow"
    try:
        for frame in (1, 0):  # changes to draw (and probe)
            console.http.post("/api/seek", json={"frame": frame}).raise_for_status()
        poll(lambda: page.locator("#link-map").inner_text().endswith("degraded"), "the map view's report", 20.0)
        assert page.locator("#link-badge").is_visible()
        assert "link degraded" in view.gui["status"].content
    finally:
        view.link.degraded_rtt_s, view.link.recovered_rtt_s = thresholds
    # A slow HTTP link (Chromium's network emulation: 800 ms latency) shows it through the API probe.
    cdp = page.context.new_cdp_session(page)
    cdp.send("Network.enable")
    cdp.send("Network.emulateNetworkConditions",
             {"offline": False, "latency": 800, "downloadThroughput": 100_000, "uploadThroughput": 100_000})
    poll(lambda: int(page.locator("#link-rtt").inner_text().split()[0]) > 500, "the API probe to see the latency",
          timeout_s=30.0)
    assert page.locator("#link-badge").is_visible()
    page.locator("#link-card-badge").scroll_into_view_if_needed()
    assert page.locator("#link-card-badge").is_visible()
    cdp.send("Network.emulateNetworkConditions",
             {"offline": False, "latency": 0, "downloadThroughput": -1, "uploadThroughput": -1})


@pytest.fixture(scope="module")
def tiled_map(tmp_path_factory):
    """A 0.5 km² procedural COG at 0.3 m (2357² px): a 590 px base layer, tiles at levels 0 and 1."""
    path = write_bench_map(tmp_path_factory.mktemp("tiled_map") / "map.tif", 0.5, progress=False)
    with GeoMap.open(path) as geomap:
        yield geomap


def test_zooming_in_brings_finer_tiles_that_show_the_orthophoto_sharply(browser, tiled_map, request):
    """The orthophoto layer alone in a viser server: zoomed in, the browser gets level-0 tiles over the
    base layer, and what it draws matches the full-resolution map far better than the base layer alone."""
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    layer = OrthophotoLayer(server, tiled_map, on_click=lambda event: None)

    def connected(client) -> None:
        layer.add_client(client)
        client.camera.on_update(lambda camera: layer.camera_changed(camera.client.client_id))

    server.on_client_connect(connected)
    context = browser.new_context(viewport=VIEWPORT)
    try:
        page = context.new_page()
        page.goto(f"http://127.0.0.1:{server.get_port()}/")
        canvas = page.locator("canvas").first
        canvas.wait_for(timeout=TIMEOUT_S * 1000)
        client = poll(lambda: next(iter(server.get_clients().values()), None), "the browser to connect")
        poll(lambda: _camera_ready(client), "the browser's camera")
        notice = page.locator("#webgl-software-rendering button")
        if notice.count():
            notice.first.click()

        target = np.array([120.0, -80.0])
        position, look_at = top_down_camera(target, 60.0)
        client.camera.up_direction = (0.0, 0.0, 1.0)
        client.camera.position, client.camera.look_at = position, look_at
        poll(lambda: np.allclose(client.camera.look_at, look_at, atol=1e-3) and np.allclose(
            client.camera.position, position, atol=1e-2), "the zoomed-in view")
        wanted = layer.wanted(CameraView.of(client.camera))
        assert wanted and {key.level for key in wanted} == {0}
        poll(lambda: set(wanted) <= set(layer.tiles(client.client_id)), "the tiles of the view")
        client.local_storage.get_item(LINK_PROBE_KEY, timeout=TIMEOUT_S)  # answered once it has them
        camera = client.camera
        screen = [(u, v) for v in np.linspace(0.15, 0.85, 20) for u in np.linspace(0.1, 0.6, 20)]
        cr = [tiled_map.local_to_pixel(screen_to_ground(camera.position, camera.wxyz, camera.fov, camera.aspect,
                                                        np.array(uv))) for uv in screen]
        c0, r0 = np.floor(np.min(cr, axis=0)).astype(int) - 2
        c1, r1 = np.ceil(np.max(cr, axis=0)).astype(int) + 2
        truth, _ = tiled_map.read(c0, r0, c1 - c0, r1 - r0)

        def error_to_the_map() -> float:
            """Median colour difference between the drawn view and the full-resolution map, both blurred
            over about one map pixel."""
            time.sleep(1.5)  # textures uploaded, frames drawn
            png = canvas.screenshot()
            shot = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].astype(np.float32)
            texel_px = tiled_map.res_m_per_px / meters_per_pixel(60.0, camera.fov, shot.shape[0])
            drawn = cv2.GaussianBlur(shot, (0, 0), texel_px)
            expected = cv2.GaussianBlur(truth.astype(np.float32), (0, 0), 1.0)
            errors = [np.abs(drawn[int(v * shot.shape[0]), int(u * shot.shape[1])]
                             - expected[int(row) - r0, int(col) - c0]).mean() for (u, v), (col, row) in zip(screen, cr)]
            return float(np.median(errors))

        with_tiles = error_to_the_map()
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(SCREENSHOTS / f"{request.node.name}.png"))
        for handle in layer.tiles(client.client_id).values():
            handle.visible = False
        base_only = error_to_the_map()
        assert with_tiles < 0.6 * base_only, (with_tiles, base_only)
    finally:
        context.close()
        layer.close()
        server.stop()
