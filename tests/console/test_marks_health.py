"""Timeline marks and the localisation health in a real session and on a real console on loopback: kept by
frame, journalled (a resumed session has them), in the report, the state JSON and the trajectory export."""

from __future__ import annotations

import csv
import io

import httpx

from app.console.commands import AddMark, Initialise, RemoveMarks, StepForward
from app.console.session import ConsoleSession

TIMEOUT_S = 60.0


def run(session, command):
    return session.submit(command).result(timeout=TIMEOUT_S)


def test_health_is_idle_then_judged_at_every_frame_and_restored_with_the_state(make_session):
    session = make_session()
    assert session.snapshot().health.state == "idle"
    gt = session.snapshot().frame.gt_pose_utm
    snap = run(session, Initialise(tuple(float(v) for v in gt)))
    shown = [snap.health]
    for _ in range(6):
        snap = run(session, StepForward())
        shown.append(snap.health)
    assert all(h.state in ("tracking", "uncertain") and h.reason for h in shown), shown
    assert [h.frame for h in shown] == list(range(7))
    from app.console.commands import StepBack

    back = run(session, StepBack())
    assert back.health == shown[-2]  # stepping back shows exactly what was shown at that frame


def test_marks_are_kept_by_frame_journalled_and_reported(console_config, console_world, console_checkpoint,
                                                         tmp_path):
    log = console_world / "bags" / "route_00"
    with ConsoleSession.open(console_config, log, console_checkpoint, journal_dir=tmp_path) as session:
        gt = session.snapshot().frame.gt_pose_utm
        run(session, Initialise(tuple(float(v) for v in gt)))
        run(session, StepForward())
        snap = run(session, AddMark("  lost here  "))
        assert [(m.frame, m.text) for m in snap.marks] == [(1, "lost here")] and snap.marks[0].t_s > 0
        snap = run(session, AddMark("gate", frame=0))
        assert [m.frame for m in snap.marks] == [0, 1]
        for bad in ("", " " * 3, "x" * 201):
            try:
                run(session, AddMark(bad))
            except ValueError as exc:
                assert "mark" in str(exc)
            else:
                raise AssertionError(f"the mark {bad!r} was accepted")
        report = session.report_markdown()
        assert "## Marks" in report and "frame 1" in report and "lost here" in report
        run(session, RemoveMarks(0))
    with ConsoleSession.open(console_config, log, console_checkpoint, journal_dir=tmp_path) as again:
        assert [(m.frame, m.text) for m in again.snapshot().marks] == [(1, "lost here")]


def test_marks_and_health_on_the_api(console_server):
    with httpx.Client(base_url=console_server.url, timeout=TIMEOUT_S) as http:
        state = http.get("/api/state").json()
        gt = state["gt"]
        assert http.post("/api/init", json={"x": gt["x"], "y": gt["y"], "theta": gt["theta"]}).status_code == 200
        state = http.post("/api/step").json()
        assert state["health"]["state"] in ("tracking", "uncertain") and state["health"]["frame"] == state["frame_index"]
        state = http.post("/api/marks", json={"text": "lost here"}).json()
        assert state["marks"][-1]["text"] == "lost here" and state["marks"][-1]["frame"] == state["frame_index"]
        assert http.post("/api/marks", json={"text": ""}).status_code == 400
        assert http.post("/api/marks", json={"text": "x", "frame": 10**9}).status_code == 400
        exported = http.get("/api/trajectory").json()
        assert exported["marks"] == state["marks"]
        rows = list(csv.reader(io.StringIO(http.get("/api/marks", params={"format": "csv"}).text)))
        assert rows[0] == ["frame", "t_s", "text"] and rows[-1][2] == "lost here"
        frame = state["marks"][-1]["frame"]
        assert http.delete(f"/api/marks/{frame}").json()["marks"] == state["marks"][:-1]
        assert http.delete(f"/api/marks/{frame}").status_code == 400
        http.post("/api/reset")


def test_a_what_if_runs_the_same_frames_from_the_same_start_and_exports_the_winner(console_server):
    import yaml

    with httpx.Client(base_url=console_server.url, timeout=TIMEOUT_S) as http:
        http.post("/api/reset")
        assert http.post("/api/whatif", json={"values": {"tau_s": 0.2}}).status_code == 409  # not initialised
        state = http.get("/api/state").json()
        gt = state["gt"]
        assert http.post("/api/init", json={"x": gt["x"], "y": gt["y"], "theta": gt["theta"]}).status_code == 200
        for _ in range(5):
            state = http.post("/api/step").json()
        tau = state["params"]["tau_s"]
        assert http.post("/api/whatif", json={"values": {"tau_s": -1}}).status_code == 400
        # The same parameters: the same engine gives the same track, frame for frame.
        same = http.post("/api/whatif", json={"values": {}}).json()["whatif"]
        assert same["first_frame"] == state["init_frame"] and same["last_frame"] == state["frame_index"]
        run = http.get("/api/whatif").json()
        assert run["error_m"] == run["current_error_m"] and same["ate_m"] == same["current_ate_m"]
        assert same["winner"] == "current"
        # Another τ_s: a second track over the same frames; the winner exports as a filter YAML.
        other = http.post("/api/whatif", json={"values": {"tau_s": tau * 4}}).json()["whatif"]
        assert other["changed"] == {"tau_s": tau * 4} and other["winner"] in ("whatif", "current")
        run = http.get("/api/whatif").json()
        assert run["frames"] == list(range(state["init_frame"], state["frame_index"] + 1))
        assert len(run["est"]) == len(run["ess"]) == len(run["frames"])
        exported = yaml.safe_load(http.get("/api/params/export", params={"which": "whatif"}).text)
        assert exported["tau_s"] == tau * 4
        winner = yaml.safe_load(http.get("/api/params/export", params={"which": "winner"}).text)
        assert winner["tau_s"] == (tau * 4 if other["winner"] == "whatif" else tau)
        assert http.get("/api/state").json()["frame_index"] == state["frame_index"]  # the current run is untouched
        assert http.delete("/api/whatif").json()["whatif"] is None
        assert http.get("/api/whatif").status_code == 404
        assert http.get("/api/params/export", params={"which": "whatif"}).status_code == 409
        http.post("/api/reset")
