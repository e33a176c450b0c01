"""The session journal: everything written as it happens, and a restarted session resuming with the same state."""

from __future__ import annotations

import json
import shutil
import time

import numpy as np
import pytest
import torch

from app.console.commands import Initialise, Play, Rerun, Reset, Seek, SetParams, SetSpeed, StepBack, StepForward
from app.console.journal import (
    JOURNAL_NAME,
    TRAJECTORY_NAME,
    SessionJournal,
    read_journal,
    read_journal_file,
    resume_records,
)
from bevpf_core.evaluation.trajectory import read_csv
from bevpf_core.localization.runner import CSV_COLUMNS

from .conftest import feed_frame, wait_until

TIMEOUT_S = 60.0


def run(session, command):
    return session.submit(command).result(TIMEOUT_S)


def resumed(session):
    """The session's first snapshot after its resume (waits for it)."""
    wait_until(lambda: session.snapshot().resumed is not None, TIMEOUT_S, "the resume")
    return session.snapshot()


def assert_same_state(a, b):
    assert (a.frame_index, a.init_frame, a.earliest_frame) == (b.frame_index, b.init_frame, b.earliest_frame)
    assert a.params == b.params
    np.testing.assert_array_equal(a.history.frame, b.history.frame)
    np.testing.assert_array_equal(a.history.csv, b.history.csv)
    assert torch.equal(a.result.particles.poses, b.result.particles.poses)
    assert torch.equal(a.result.particles.log_weights, b.result.particles.log_weights)


def test_a_restarted_session_continues_from_the_last_frame_identically(make_session, tmp_path):
    """Operations of every kind, a restart on a copy of the journal taken at frame k (what a crash there
    leaves), and the next two steps: identical to those of the session that went on."""
    journal = tmp_path / "journal"
    a = make_session(journal_dir=journal)
    run(a, Seek(frame=2))
    run(a, Initialise(tuple(float(v) for v in a.snapshot().frame.gt_pose_utm)))
    for _ in range(3):
        run(a, StepForward())
    run(a, SetParams({"tau_s": 0.5, "num_particles": 48}))  # resamples the current set with the generator
    for _ in range(3):
        run(a, StepForward())
    run(a, StepBack())
    run(a, StepBack())
    run(a, Rerun())
    run(a, SetSpeed(50))
    at_k = run(a, Seek(frame=12))  # a forward seek: steps
    crash = tmp_path / "at_frame_12"
    shutil.copytree(journal, crash)
    later = [run(a, StepForward()), run(a, StepForward())]

    b = make_session(journal_dir=crash)
    state = resumed(b)
    assert "every estimate identical to the journal's" in state.resumed and state.status == "ready"
    assert_same_state(state, at_k)
    assert state.speed == 50 and not state.playing
    for want in later:
        assert_same_state(run(b, StepForward()), want)
    # The trajectory file: each frame's first estimate, in time order (here the chain re-ran its frames
    # identically); the resumed session appended to it.
    rows, final = read_csv(crash / TRAJECTORY_NAME), later[-1].history
    np.testing.assert_array_equal(rows.t_s, final.t)
    np.testing.assert_array_equal(rows.xy, final.est_utm[:, :2])
    commands = [r["command"] for r in read_journal(crash) if r["type"] == "command"]
    assert commands[:4] == ["Seek", "Initialise", "StepForward", "StepForward"]
    params = next(r for r in read_journal(crash) if r["type"] == "command" and r["command"] == "SetParams")
    assert params["args"] == {"values": {"tau_s": 0.5, "num_particles": 48}} and params["ok"]


@pytest.mark.slow
def test_a_crash_while_playing_loses_at_most_the_frame_in_progress(make_session, tmp_path):
    """The journal folder copied at an arbitrary moment of playback (a crash there) resumes at its last frame,
    on the very estimates the session computed; the trajectory file lost at most the frame in progress."""
    journal = tmp_path / "journal"
    a = make_session(journal_dir=journal)
    run(a, Initialise(tuple(float(v) for v in a.snapshot().frame.gt_pose_utm)))
    run(a, SetSpeed(100))
    run(a, Play())
    wait_until(lambda: (a.snapshot().frame_index or 0) >= 8, TIMEOUT_S, "playback")
    crash = tmp_path / "crash"
    shutil.copytree(journal, crash)  # mid-write: a line may be cut short
    wait_until(lambda: a.snapshot().status == "at_end", TIMEOUT_S, "the end of the log")
    full = a.snapshot().history

    records = read_journal(crash)
    frames = [r["frame"] for r in records if r["type"] == "op" and r["op"] in ("start", "step")]
    b = make_session(journal_dir=crash)
    state = resumed(b)
    assert state.frame_index == frames[-1] >= 8 and "identical" in state.resumed
    k = len(state.history)
    np.testing.assert_array_equal(state.history.csv, full.csv[:k])
    rows = read_csv(crash / TRAJECTORY_NAME)  # copied after the journal: as many rows, or one more
    assert len(rows) - len(frames) in (0, 1)
    np.testing.assert_array_equal(rows.xy[:k], full.est_utm[:k, :2])
    again = run(b, StepForward())
    np.testing.assert_array_equal(again.history.csv[-1], full.csv[k])


def test_lines_cut_short_by_a_crash_are_dropped_and_the_files_stay_valid(make_session, tmp_path):
    journal = tmp_path / "journal"
    a = make_session(journal_dir=journal)
    run(a, Initialise(tuple(float(v) for v in a.snapshot().frame.gt_pose_utm)))
    want = run(a, StepForward())
    a.close()
    with (journal / JOURNAL_NAME).open("a") as f:
        f.write('{"type": "op", "op": "step", "fra')  # the process died in the middle of a line
    with (journal / TRAJECTORY_NAME).open("a") as f:
        f.write("1.25,603000.")
    b = make_session(journal_dir=journal)
    assert_same_state(resumed(b), want)
    run(b, StepForward())
    b.close()
    for line in (journal / JOURNAL_NAME).read_text().splitlines():
        json.loads(line)
    rows = (journal / TRAJECTORY_NAME).read_text().splitlines()
    assert rows[0] == ",".join(CSV_COLUMNS) and len(rows) == 1 + 3
    assert all(len(r.split(",")) == len(CSV_COLUMNS) for r in rows)


def test_a_journal_of_another_set_up_is_refused(make_session, tmp_path):
    journal = tmp_path / "journal"
    make_session(journal_dir=journal).close()
    with pytest.raises(ValueError, match="seed = 0, this one has 1"):
        make_session(journal_dir=journal, seed=1)
    (journal / JOURNAL_NAME).write_text('{"type": "op", "op": "step"}\nnot json\n')
    with pytest.raises(ValueError, match="line 2: not JSON"):
        make_session(journal_dir=journal)


def test_a_live_session_resumes_around_its_last_estimate(make_live_session, console_world, tmp_path):
    from bevpf_core.data import open_log

    log = open_log(console_world / "bags" / "route_00")
    journal = tmp_path / "journal"
    a = make_live_session(journal_dir=journal)
    feed_frame(a.assembler, log[0])
    wait_until(lambda: a.snapshot().num_frames == 1, TIMEOUT_S, "a live frame")
    run(a, SetParams({"tau_s": 0.25}))
    run(a, Initialise(tuple(float(v) for v in log[0].gt_pose_utm)))
    for i in (1, 2, 3):
        feed_frame(a.assembler, log[i])
        wait_until(lambda i=i: a.snapshot().frame_index == i, TIMEOUT_S, f"live frame {i}")
    last = a.snapshot().result
    a.close()

    b = make_live_session(journal_dir=journal)
    state = resumed(b)
    assert state.params.tau_s == 0.25 and state.frame_index is None
    assert "re-initialises around the last estimate" in state.resumed
    for i in (4, 5):  # the robot's stream goes on
        feed_frame(b.assembler, log[i])
    wait_until(lambda: b.snapshot().frame_index is not None and b.snapshot().playing, TIMEOUT_S, "the re-initialisation")
    snap = b.snapshot()
    assert snap.init_frame == 0 and "around the journal's last estimate" in " ".join(snap.events)
    start = snap.history.est_utm[0]
    assert np.hypot(*(start[:2] - last.pose_utm[:2])) < 3 * np.sqrt(max(np.trace(last.covariance[:2, :2]), 9.0))
    time.sleep(0.1)
    assert b.worker_alive


# ------------------------------------------------------------------------------------------ compaction


def _op(op, **fields):
    return {"type": "op", "op": op, **fields}


def _log_journal():
    """A log session's records: an old log, a switch, a reset (the cut), and operations after it."""
    return [
        {"type": "session", "mode": "log", "seed": 0},
        _op("load", log="/logs/a"), _op("params", values={"tau_s": 0.05}), _op("start", frame=0, kind="pose"),
        _op("step", frame=1, estimate=[1.0, 2.0, 0.1]),
        {"type": "command", "command": "OpenLog"}, _op("load", log="/logs/b"),
        _op("params", values={"tau_s": 0.5}), _op("speed", factor=4.0), {"type": "marks", "marks": [1]},
        _op("start", frame=3, kind="pose"), _op("step", frame=4, estimate=[5.0, 6.0, 0.2]),
        {"type": "event", "text": "reset"}, _op("fresh", cursor=4),
        {"type": "session", "mode": "log", "seed": 0, "resumed": True},
        _op("cursor", frame=5), _op("start", frame=5, kind="pose"), _op("step", frame=6, estimate=[7.0, 8.0, 0.3]),
        {"type": "command", "command": "StepForward"}, {"type": "marks", "marks": [1, 6]},
    ]


def test_a_log_journal_compacts_to_what_its_replay_reads():
    records = _log_journal()
    kept = resume_records(records)
    # The log of the last load before the cut, the parameters and speed in effect there, the cut and all after it.
    assert kept == [records[i] for i in (6, 7, 8, 13, 14, 15, 16, 17, 19)]
    assert resume_records(kept) == kept  # compacting again changes nothing


def test_a_live_journal_compacts_to_its_last_estimate_and_parameters():
    steps = [_op("step", frame=i, estimate=[float(i), 0.0, 0.0]) for i in range(1, 200)]
    records = [{"type": "session", "mode": "live"}, _op("load", log="live"), _op("params", values={"tau_s": 1.0}),
               _op("start", frame=0, kind="pose", estimate=[0.0, 0.0, 0.0]), *steps,
               _op("params", values={"tau_s": 0.25}), _op("step", frame=200, estimate=None)]
    kept = resume_records(records)
    assert kept == [records[0], records[1], steps[-1], records[-2]]
    # A reset after the last estimate: nothing to re-initialise around.
    reset = [*records, _op("live_reset")]
    assert resume_records(reset) == [records[0], records[-2], reset[-1]]


def test_a_journal_past_its_bound_is_compacted_and_the_full_one_kept(tmp_path):
    journal = SessionJournal(tmp_path, max_bytes=4000, keep_rotated=2)
    journal.write("session", mode="live")
    journal.write("op", op="load", log="live")
    written = []
    for i in range(400):
        journal.write("op", op="step", frame=i, estimate=[float(i), 1.0, 0.5], sigma=[0.1, 0.1, 0.01])
        written.append(i)
        journal.wait_compaction()  # one write at a time: what the bound allows, without the race
        assert (tmp_path / JOURNAL_NAME).stat().st_size < 4000 + 400  # past the bound by at most one record
    journal.close()
    records = read_journal(tmp_path)
    assert [r["type"] for r in records[:3]] == ["session", "op", "op"]
    assert [r.get("op") for r in records if r["type"] == "op"][:2] == ["load", "step"]
    assert records[-1]["frame"] == 399  # every record after the last compaction is there
    assert journal.compactions >= 10
    rotated = journal.rotated()
    n = journal.compactions
    assert [p.name for p in rotated] == [f"journal.{n - 1}.jsonl", f"journal.{n}.jsonl"]
    # The kept files hold the full journal up to each compaction: the newest ends where the live one took over.
    last_full = read_journal_file(rotated[-1])
    compacted = next(r for r in records if r["type"] == "compacted")
    assert compacted["rotated"] == rotated[-1].name and compacted["records"] == len(last_full)
    steps = [r["frame"] for r in last_full if r.get("op") == "step"]
    assert steps == sorted(steps) and records[2]["frame"] == steps[-1]


def test_lines_written_while_a_compaction_runs_are_all_kept(tmp_path):
    """A writer that does not wait: compactions run beside it, and every line lands in the live journal
    or in a kept one, each in order."""
    journal = SessionJournal(tmp_path, max_bytes=20_000, keep_rotated=None)
    journal.write("session", mode="live")
    journal.write("op", op="load", log="live")
    for i in range(5000):
        journal.write("op", op="step", frame=i, estimate=[float(i), 1.0, 0.5])
    journal.close()
    assert journal.compactions >= 3
    seen = set()
    for path in [*journal.rotated(), tmp_path / JOURNAL_NAME]:
        frames = [r["frame"] for r in read_journal_file(path) if r.get("op") == "step"]
        assert frames == sorted(frames), path.name
        seen.update(frames)
    assert seen == set(range(5000))
    assert [r["frame"] for r in read_journal(tmp_path) if r.get("op") == "step"][-1] == 4999


def test_a_journal_that_cannot_shrink_is_not_rewritten_on_every_line(tmp_path):
    journal = SessionJournal(tmp_path, max_bytes=2000, keep_rotated=None)
    journal.write("session", mode="log")
    journal.write("op", op="load", log="/logs/a")
    for i in range(2000):  # a log session's replay needs every step since the load
        journal.write("op", op="step", frame=i, estimate=[float(i), 0.0, 0.0])
    journal.close()
    assert len(read_journal(tmp_path)) >= 2000  # nothing a resume needs was dropped
    assert journal.compactions <= 8  # the bound doubles with what cannot go: log2(2000 × 70 B / 2 kB) + 1
    assert len(journal.rotated()) == journal.compactions


def test_a_compaction_interrupted_by_a_crash_leaves_the_whole_journal(tmp_path):
    journal = SessionJournal(tmp_path)
    journal.write("session", mode="log")
    journal.write("op", op="load", log="/logs/a")
    journal.close()
    before = (tmp_path / JOURNAL_NAME).read_bytes()
    (tmp_path / (JOURNAL_NAME + ".compacting")).write_text('{"type": "session"}\n{"type": "op", "op"')
    again = SessionJournal(tmp_path)  # the half-written compaction is dropped; the journal is as it was
    again.close()
    assert (tmp_path / JOURNAL_NAME).read_bytes() == before
    assert not (tmp_path / (JOURNAL_NAME + ".compacting")).exists()


def _with_journal_bound(config, max_bytes):
    return config.model_copy(update={"server": config.server.model_copy(update={"journal_max_mb": max_bytes / 2**20})})


def test_a_compacted_journal_resumes_a_log_session_identically(make_session, console_config, tmp_path):
    """The operations of the first test under a 3 kB bound (compacted several times while they ran): the
    restarted session reaches the same state, and the rotated files hold every command."""
    config = _with_journal_bound(console_config, 3000)
    journal = tmp_path / "journal"
    a = make_session(config=config, journal_dir=journal)
    run(a, Seek(frame=2))
    run(a, Initialise(tuple(float(v) for v in a.snapshot().frame.gt_pose_utm)))
    for _ in range(3):
        run(a, StepForward())
    run(a, Reset())  # a fresh state: what came before it is not needed to resume
    run(a, Initialise(tuple(float(v) for v in a.snapshot().frame.gt_pose_utm)))
    run(a, SetParams({"tau_s": 0.5, "num_particles": 48}))
    for _ in range(4):
        run(a, StepForward())
    run(a, StepBack())
    at_k = run(a, Rerun())
    crash = tmp_path / "copy"
    shutil.copytree(journal, crash)
    later = run(a, StepForward())

    rotated = sorted(crash.glob("journal.*.jsonl"))
    assert rotated and (crash / JOURNAL_NAME).stat().st_size < 2 * 3000 + 2000
    kept = read_journal(crash)
    assert sum(r["type"] == "compacted" for r in kept) == 1
    everything = [r for path in rotated for r in read_journal_file(path)] + kept
    commands = [r["command"] for r in everything if r["type"] == "command"]
    assert {"Seek", "Initialise", "StepForward", "Reset", "SetParams", "StepBack", "Rerun"} <= set(commands)

    b = make_session(config=config, journal_dir=crash)
    state = resumed(b)
    assert "every estimate identical to the journal's" in state.resumed
    assert_same_state(state, at_k)
    assert_same_state(run(b, StepForward()), later)


def test_a_compacted_live_journal_resumes_around_its_last_estimate(make_live_session, console_config, console_world,
                                                                    tmp_path):
    from bevpf_core.data import open_log

    config = _with_journal_bound(console_config, 2000)
    log = open_log(console_world / "bags" / "route_00")
    journal = tmp_path / "journal"
    a = make_live_session(config=config, journal_dir=journal)
    feed_frame(a.assembler, log[0])
    wait_until(lambda: a.snapshot().num_frames == 1, TIMEOUT_S, "a live frame")
    run(a, SetParams({"tau_s": 0.25}))
    run(a, Initialise(tuple(float(v) for v in log[0].gt_pose_utm)))
    for i in range(1, 8):
        feed_frame(a.assembler, log[i])
        wait_until(lambda i=i: a.snapshot().frame_index == i, TIMEOUT_S, f"live frame {i}")
    last = a.snapshot().result
    a.close()
    assert sorted(journal.glob("journal.*.jsonl"))  # compacted at least once
    ops = [r for r in read_journal(journal) if r["type"] == "op"]
    assert len(ops) < 8  # a live journal compacts to a few operations

    b = make_live_session(config=config, journal_dir=journal)
    state = resumed(b)
    assert state.params.tau_s == 0.25 and "re-initialises around the last estimate" in state.resumed
    assert f"({last.pose_utm[0]:.2f}, {last.pose_utm[1]:.2f}," in state.resumed
