"""The console's web app on a real server on loopback: every REST route, the state stream, the viser proxy."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import httpx
import msgspec
import numpy as np
import pytest
import viser
import websockets
import yaml
import zstandard

from app.console.api import PANEL_NAMES
from bevpf_core.config import FilterConfig
from bevpf_core.evaluation.trajectory import read_csv
from bevpf_core.localization.runner import CSV_COLUMNS

CONTRACT_ROUTES = {
    ("get", "/api/health"), ("get", "/api/state"), ("get", "/api/estimate"), ("get", "/api/trajectory"),
    ("get", "/api/params"), ("put", "/api/params"), ("post", "/api/params/reset"), ("get", "/api/params/export"),
    ("post", "/api/init"), ("post", "/api/global_localise"), ("post", "/api/reset"), ("post", "/api/step"),
    ("post", "/api/step_back"), ("post", "/api/seek"), ("post", "/api/play"), ("post", "/api/pause"),
    ("post", "/api/speed"), ("post", "/api/rerun"), ("get", "/api/logs"), ("post", "/api/log"),
    ("get", "/api/report"), ("get", "/api/panels/{name}.png"), ("get", "/api/history"),
    ("get", "/api/region_tool"), ("post", "/api/region_tool"),
}


@pytest.fixture
def client(console_server):
    """An HTTP client on a session reset to its first log, uninitialised, with the config's parameters."""
    with httpx.Client(base_url=console_server.url, timeout=60.0) as c:
        assert c.post("/api/log", json={"path": "route_00"}).status_code == 200
        assert c.post("/api/params/reset").status_code == 200
        yield c


def init_at_gt(client) -> dict:
    gt = client.get("/api/state").json()["gt"]
    response = client.post("/api/init", json={"x": gt["x"], "y": gt["y"], "theta": gt["theta"]})
    assert response.status_code == 200, response.text
    return response.json()


def test_health_state_and_openapi(client):
    health = client.get("/api/health").json()
    assert health["status"] == "ok" and health["worker_alive"] and health["log_name"] == "route_00"
    state = client.get("/api/state").json()
    assert state["status"] == "idle" and state["frame_index"] is None and state["estimate"] is None
    assert state["gt"] is not None and state["num_frames"] > 20 and state["num_particles"] == 32
    m = state["map"]
    assert m["west"] < m["east"] and m["south"] < m["north"] and m["epsg"] == 32617 and m["res_m_per_px"] == 0.3
    assert state["params"] == client.get("/api/params").json()["config"]
    spec = client.get("/openapi.json").json()
    listed = {(method, path) for path, item in spec["paths"].items() for method in item}
    assert CONTRACT_ROUTES <= listed
    assert "InitRequest" in spec["components"]["schemas"] and "StateModel" in spec["components"]["schemas"]
    docs = client.get("/docs")
    assert docs.status_code == 200 and "swagger" in docs.text.lower()


def test_init_step_step_back_seek_and_estimate(client, console_server):
    assert client.post("/api/step").status_code == 409
    state = init_at_gt(client)
    assert state["status"] == "ready" and state["frame_index"] == 0 and state["error_m"] < 3.0
    est = state["estimate"]
    assert np.array(est["cov"]).shape == (3, 3) and 40.0 < est["lat"] < 41.0 and -80.0 < est["lon"] < -79.0
    assert client.post("/api/step").json()["frame_index"] == 1
    assert client.post("/api/step").json()["frame_index"] == 2
    back = client.post("/api/step_back").json()
    assert back["frame_index"] == 1
    assert client.post("/api/seek", json={"frame": 6}).json()["frame_index"] == 6
    t1 = back["time_from_start_s"]
    assert client.post("/api/seek", json={"time_s": t1}).json()["frame_index"] == 1
    estimate = client.get("/api/estimate").json()
    assert estimate["frame_index"] == 1 and estimate["estimate"]["x"] == back["estimate"]["x"]
    rerun = client.post("/api/rerun").json()
    assert rerun["frame_index"] == 1 and rerun["estimate"]["x"] == back["estimate"]["x"]
    # lat/lon initialisation lands on the same UTM point.
    lat, lon = est["lat"], est["lon"]
    by_latlon = client.post("/api/init", json={"x": lon, "y": lat, "theta": est["theta"], "frame": "latlon",
                                               "sigma_xy_m": 0.0, "sigma_yaw_rad": 0.0}).json()
    assert by_latlon["frame_index"] == 1
    particles = console_server.session.snapshot().result.particles.poses
    assert float(particles[:, :2].std(dim=0).max()) < 1e-3  # a zero spread: every particle on the pose
    np.testing.assert_allclose([by_latlon["estimate"]["x"], by_latlon["estimate"]["y"]], [est["x"], est["y"]], atol=0.05)


def test_initialise_at_the_gps_fix_and_the_reliability_fields(client):
    state = client.get("/api/state").json()
    assert state["live"] is False and state["ingest"] is None and state["resumed"] is None
    assert state["faults"] == {"frames_skipped": 0, "estimate_recoveries": 0, "degenerate_updates": 0,
                               "depth_cleaned": 0}
    gps, gt = state["gps"], state["gt"]
    assert np.array(gps["cov"]).shape == (2, 2) and np.hypot(gps["x"] - gt["x"], gps["y"] - gt["y"]) < 20.0
    assert client.post("/api/init", json={"theta": gt["theta"]}).status_code == 422  # x, y needed for utm
    done = client.post("/api/init", json={"theta": gt["theta"], "frame": "gps"})
    assert done.status_code == 200 and "at the GPS fix" in done.json()["message"]
    np.testing.assert_allclose([done.json()["estimate"]["x"], done.json()["estimate"]["y"]], [gps["x"], gps["y"]],
                               atol=3 * max(np.sqrt(gps["cov"][0][0]), 3.0))


def test_global_localise_in_a_region(client, console_server):
    state = client.get("/api/state").json()
    assert state["global_localise_available"]
    gt, gps = state["gt"], state["gps"]
    done = client.post("/api/global_localise")  # no body: the GPS fix's 3σ disc
    assert done.status_code == 200, done.text
    body = done.json()
    assert body["frame_index"] == 0 and body["status"] == "ready" and body["progress"] is None
    assert "global localisation at frame 0 in the disc of" in body["message"] and "GPS fix" in body["message"]
    assert np.hypot(body["estimate"]["x"] - gps["x"], body["estimate"]["y"] - gps["y"]) < 40.0
    disc = client.post("/api/global_localise", json={"region": "disc", "x": gt["x"] + 5, "y": gt["y"], "radius_m": 20})
    assert disc.status_code == 200
    assert f"disc of 20 m around ({gt['x'] + 5:.1f}, {gt['y']:.1f})" in disc.json()["message"]
    lat, lon = body["estimate"]["lat"], body["estimate"]["lon"]
    by_latlon = client.post("/api/global_localise", json={"region": "disc", "frame": "latlon", "x": lon, "y": lat,
                                                          "radius_m": 25})
    assert by_latlon.status_code == 200
    assert f"around ({body['estimate']['x']:.1f}, {body['estimate']['y']:.1f})" in by_latlon.json()["message"]
    box = client.post("/api/global_localise", json={"region": "box", "x": gt["x"] - 20, "y": gt["y"] - 20,
                                                    "x2": gt["x"] + 20, "y2": gt["y"] + 20})
    assert box.status_code == 200 and "in the box x" in box.json()["message"]
    whole = client.post("/api/global_localise", json={"region": "map"})
    assert whole.status_code == 200 and "in the whole map" in whole.json()["message"]
    session = console_server.session
    assert session.snapshot().result.particles.num_particles == 32
    schema = client.get("/openapi.json").json()["components"]["schemas"]
    assert "GlobalLocaliseRequest" in schema


def test_global_localise_errors_name_the_field_and_the_server_keeps_serving(client):
    gt = client.get("/api/state").json()["gt"]

    def detail(body, code):
        response = client.post("/api/global_localise", content=json.dumps(body, allow_nan=True),
                               headers={"content-type": "application/json"})
        assert response.status_code == code, response.text
        return response.json()["detail"]

    disc = {"region": "disc", "x": gt["x"], "y": gt["y"]}
    assert "radius_m must be a finite number > 0, got 0.0" in detail({**disc, "radius_m": 0}, 400)
    assert "radius_m must be a finite number > 0, got -5.0" in detail({**disc, "radius_m": -5}, 400)
    assert "radius_m must be a finite number > 0, got nan" in detail({**disc, "radius_m": float("nan")}, 400)
    assert "radius_m" in detail({**disc, "radius_m": float("inf")}, 400)
    assert "center must be two finite numbers" in detail({**disc, "x": float("nan"), "radius_m": 10}, 400)
    missing = detail(disc, 422)
    assert any("radius_m is required with region=disc" in e["msg"] for e in missing)
    assert "has zero area" in detail({"region": "box", "x": gt["x"], "y": gt["y"], "x2": gt["x"] + 10, "y2": gt["y"]},
                                     400)
    assert any("x2, y2 are required with region=box" in e["msg"]
               for e in detail({"region": "box", "x": 1.0, "y": 2.0}, 422))
    off = detail({"region": "disc", "x": gt["x"] + 5000, "y": gt["y"], "radius_m": 100}, 400)
    assert "lies outside the map (UTM x" in off and "disc of 100 m around" in off
    assert "lat/lon out of range" in detail({"region": "disc", "frame": "latlon", "x": 0, "y": 95, "radius_m": 5}, 400)
    assert "k_sigma" in detail({"region": "gps", "k_sigma": 0}, 400)
    assert detail({"region": "ring"}, 422)
    assert client.get("/api/health").json()["worker_alive"]
    assert client.post("/api/global_localise", json={"region": "map"}).status_code == 200  # and still works


def test_command_errors_are_4xx_with_clear_messages(client):
    def detail(response, code):
        assert response.status_code == code, response.text
        return response.json()["detail"]

    assert "initialise the pose first" in detail(client.post("/api/step_back"), 409)
    assert "initialise the pose first" in detail(client.post("/api/play"), 409)
    assert "outside the map's bounds" in detail(client.post("/api/init", json={"x": 0, "y": 0, "theta": 0}), 400)
    assert "lat/lon out of range" in detail(
        client.post("/api/init", json={"x": 0, "y": 95, "theta": 0, "frame": "latlon"}), 400)
    assert client.post("/api/init", json={"x": 1.0}).status_code == 422  # missing fields: FastAPI's validation
    assert "no live source" in detail(client.post("/api/live/reset"), 409)
    assert "exactly one of frame and time_s" in detail(client.post("/api/seek", json={}), 400)
    assert "outside the log's frames" in detail(client.post("/api/seek", json={"frame": 10_000}), 400)
    assert "speed factor" in detail(client.post("/api/speed", json={"factor": -1}), 400)
    assert "unknown parameter 'bogus'" in detail(client.put("/api/params", json={"bogus": 1}), 400)
    assert "parameter 'tau_s'" in detail(client.put("/api/params", json={"tau_s": 0}), 400)
    assert "outside the data root" in detail(client.post("/api/log", json={"path": "../aerial.tif"}), 400)
    assert "no such log" in detail(client.post("/api/log", json={"path": "route_99"}), 404)
    assert "no panel 'nope'" in detail(client.get("/api/panels/nope.png"), 404)
    state = client.get("/api/state").json()
    assert state["status"] == "error" and "LoadLog" in state["message"]
    assert client.get("/api/health").json()["worker_alive"]
    init_at_gt(client)
    assert client.post("/api/step").status_code == 200


def test_params_get_put_reset_export(client):
    params = client.get("/api/params").json()
    assert params["params"] == params["config"] and params["changed"] == []
    changed = client.put("/api/params", json={"tau_s": 0.05, "motion_noise_frac": [0.2, 0.2, 0.1]}).json()
    assert changed["params"]["tau_s"] == 0.05 and changed["params"]["motion_noise_frac"] == [0.2, 0.2, 0.1]
    assert changed["changed"] == ["motion_noise_frac", "tau_s"] and changed["config"]["tau_s"] == 1.0
    assert client.get("/api/state").json()["params"]["tau_s"] == 0.05
    export = client.get("/api/params/export")
    assert export.status_code == 200 and export.headers["content-type"].startswith("application/x-yaml")
    assert "Changed from the config: motion_noise_frac, tau_s" in export.text
    assert FilterConfig.model_validate(yaml.safe_load(export.text)) == FilterConfig.model_validate(changed["params"])
    reset = client.post("/api/params/reset").json()
    assert reset["params"] == reset["config"] and reset["changed"] == []


def test_play_pause_speed(client):
    init_at_gt(client)
    assert client.post("/api/speed", json={"factor": 50}).json()["speed"] == 50
    assert client.post("/api/play").json()["playing"]
    paused = client.post("/api/pause").json()
    assert not paused["playing"] and paused["status"] in ("ready", "at_end")


def test_trajectory_history_report(client, tmp_path):
    init_at_gt(client)
    for _ in range(3):
        client.post("/api/step")
    data = client.get("/api/trajectory").json()
    assert data["columns"] == list(CSV_COLUMNS) and data["frames"] == [0, 1, 2, 3] and len(data["rows"]) == 4
    csv = client.get("/api/trajectory", params={"format": "csv"})
    assert csv.headers["content-type"].startswith("text/csv")
    assert 'filename="route_00_trajectory.csv"' in csv.headers["content-disposition"]
    path = tmp_path / "t.csv"
    path.write_text(csv.text)
    traj = read_csv(path)
    np.testing.assert_array_equal(traj.t_s, [row[0] for row in data["rows"]])
    history = client.get("/api/history").json()
    assert history["frame"] == [0, 1, 2, 3] and len(history["est_utm"][0]) == 3 and len(history["gps_utm"][0]) == 2
    assert all(e is not None and e < 5.0 for e in history["error_m"])
    report = client.get("/api/report")
    assert report.headers["content-type"].startswith("text/markdown")
    assert "## Accuracy so far" in report.text and "| estimate | 4 |" in report.text
    assert client.get("/api/trajectory", params={"format": "xml"}).status_code == 422


def test_logs_and_load_log(client):
    logs = client.get("/api/logs").json()
    assert [e["path"] for e in logs["logs"]] == ["route_00", "route_01"]
    assert logs["data_root"].endswith("bags") and logs["current"].endswith("route_00")
    state = client.post("/api/log", json={"path": "route_01"}).json()
    assert state["log_name"] == "route_01" and state["status"] == "idle"


def test_panels(client):
    init_at_gt(client)
    for name in PANEL_NAMES:
        response = client.get(f"/api/panels/{name}.png")
        assert response.status_code == 200, f"{name}: {response.text[:200]}"
        assert response.headers["content-type"] == "image/png" and response.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert client.get("/api/panels/rgb.png").content == client.get("/api/panels/rgb.png").content


def test_two_stream_clients_both_get_updates(client, console_server):
    url = console_server.url.replace("http://", "ws://") + "/api/stream"

    async def watch():
        async with websockets.connect(url) as a, websockets.connect(url) as b:
            first_a, first_b = json.loads(await a.recv()), json.loads(await b.recv())
            assert first_a["version"] == first_b["version"]
            await asyncio.to_thread(init_at_gt, client)
            target = console_server.session.snapshot().version

            async def until(ws):
                while True:
                    state = json.loads(await asyncio.wait_for(ws.recv(), 30))
                    if state["version"] >= target:
                        return state

            got_a, got_b = await asyncio.gather(until(a), until(b))
            assert got_a["frame_index"] == got_b["frame_index"] == 0 and got_a["estimate"] == got_b["estimate"]

    asyncio.run(watch())


def _decode_viser(message: bytes) -> dict:
    """One viser websocket message: 8-byte sizes, zstd msgpack (see viser/infra/_infra.py)."""
    size = int.from_bytes(message[:8], "little")
    compressed = int.from_bytes(message[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(message[16 : 16 + compressed], max_output_size=size)
    return msgspec.msgpack.decode(inner)


def test_viser_is_proxied_under_one_url(console_server):
    assert console_server.viser_server.get_host() == "127.0.0.1"
    index = Path(viser.__file__).parent / "client" / "build" / "index.html"
    with httpx.Client(base_url=console_server.url) as c:
        page = c.get("/viser/")
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert page.content == index.read_bytes()
        assert c.get("/viser", follow_redirects=False).headers["location"] == "/viser/"
    base = console_server.url.replace("http://", "ws://")

    async def connect():
        # The client connects to its page URL without the trailing slash.
        async with websockets.connect(base + "/viser", subprotocols=[f"viser-v{viser.__version__}"],
                                      max_size=None) as ws:
            assert ws.subprotocol == f"viser-v{viser.__version__}"
            decoded = _decode_viser(await asyncio.wait_for(ws.recv(), 30))
            assert decoded["messages"] and all("type" in m for m in decoded["messages"])
        # viser's version check goes through the proxy too.
        async with websockets.connect(base + "/viser/", subprotocols=["viser-v0.0.0"]) as ws:
            with pytest.raises(websockets.ConnectionClosed) as closed:
                await asyncio.wait_for(ws.recv(), 30)
            assert closed.value.rcvd.code == 1002 and "Version mismatch" in closed.value.rcvd.reason

    asyncio.run(connect())


def test_console_command_arguments_are_checked(console_world, capsys):
    from app import cli

    log = str(console_world / "bags" / "route_00")
    assert cli.main(["console", "--dataset", str(console_world), "--map", str(console_world / "aerial.tif")]) == 2
    assert "--dataset brings its recordings' maps and source configs" in capsys.readouterr().err
    assert cli.main(["console", "--dataset", str(console_world), "--log", "route_99"]) == 2
    assert "no recording named 'route_99' (known: route_00, route_01)" in capsys.readouterr().err
    assert cli.main(["console", "--dataset", str(console_world / "nope")]) == 2
    assert "no dataset manifest there" in capsys.readouterr().err
    assert cli.main(["console", "--map", str(console_world / "aerial.tif")]) == 2
    assert "--map needs --log" in capsys.readouterr().err
    assert cli.main(["console", "--log", log, "--model", str(console_world / "nope.pt")]) == 2
    assert "no such checkpoint" in capsys.readouterr().err
    assert cli.main(["console", "--port", "0", "--log", log, "--model", log]) == 2
    assert "--port 0" in capsys.readouterr().err


def test_the_console_gives_the_method_its_own_settings(console_world, console_checkpoint, monkeypatch, capsys):
    """`bevpf console --method retrieval`: the retrieval filter's own τ_s of configs/methods/default.yaml,
    as `bevpf run` and `bevpf eval` give it; a --set of the same key wins."""
    import yaml

    from app import cli
    from app.console.session import ConsoleSession
    from app.paths import config_file

    configs = []

    def stop(config, *args, **kwargs):
        configs.append(config)
        raise RuntimeError("stopped before the session")

    monkeypatch.setattr(ConsoleSession, "open", stop)
    base = ["console", "--log", str(console_world / "bags" / "route_00"), "--model", str(console_checkpoint),
            "--no-journal", "--port", str(_free_port())]
    shipped = yaml.safe_load(config_file("methods").read_text())["retrieval"]["filter.tau_s"]
    for extra in (["--method", "retrieval"], ["--method", "retrieval", "--set", "filter.tau_s=0.4"], []):
        with pytest.raises(RuntimeError, match="stopped before the session"):
            cli.main([*base, *extra])
    retrieval, told, bevpf = (c.filter.tau_s for c in configs)
    assert (retrieval, told) == (shipped, 0.4) and bevpf != shipped
    assert f"retrieval's own settings ({config_file('methods')}): filter.tau_s={shipped}" in capsys.readouterr().out


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.slow
def test_the_console_command_serves_and_stops_cleanly_on_sigterm(console_world, console_checkpoint, tmp_path):
    """`bevpf console --private --journal DIR`: a generated token printed once, nothing without it, the
    journal written; SIGTERM stops it cleanly."""
    import os
    import re
    import signal
    import subprocess
    import sys
    import time

    from app.console.journal import read_journal

    port = _free_port()
    out = (tmp_path / "console.log").open("w")
    env = {k: v for k, v in os.environ.items() if k != "BEVPF_TOKEN"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "console", "--port", str(port), "--threads", "1", "--log", str(console_world / "bags" / "route_00"),
         "--model", str(console_checkpoint), "--set", "filter.num_particles=16", "--private",
         "--journal", str(tmp_path / "journal")],
        stdout=out, stderr=subprocess.STDOUT, env=env,
    )
    try:
        deadline = time.monotonic() + 120
        health = None
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                health = httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=2)
                break
            except httpx.HTTPError:
                time.sleep(0.2)
        assert health is not None and health.status_code == 401, (tmp_path / "console.log").read_text()
        printed = re.findall(r"operator token \(printed once\): (\S+)", (tmp_path / "console.log").read_text())
        assert len(printed) == 1
        auth = {"Authorization": f"Bearer {printed[0]}"}
        state = httpx.get(f"http://127.0.0.1:{port}/api/state", headers=auth).json()
        assert state["num_particles"] == 16 and state["params"]["num_particles"] == 16
        gt = state["gt"]
        init = httpx.post(f"http://127.0.0.1:{port}/api/init", json={"x": gt["x"], "y": gt["y"], "theta": gt["theta"]},
                          headers=auth, timeout=60)
        assert init.status_code == 200 and init.json()["frame_index"] == 0
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        out.close()
    text = (tmp_path / "console.log").read_text()
    assert f"bevpf console: http://127.0.0.1:{port}" in text and "Traceback" not in text
    records = read_journal(tmp_path / "journal")
    assert [r["op"] for r in records if r["type"] == "op"] == ["load", "params", "start"]
    assert (tmp_path / "journal" / "trajectory.csv").read_text().count("\n") == 2  # the header and frame 0
