"""ConsoleSession: commands on the worker thread, exact step back, seeking, live parameters, errors."""

from __future__ import annotations

import dataclasses
import math
import threading
import time

import numpy as np
import pytest
import torch
import yaml

from app.console.commands import GlobalLocalise, Initialise, Interrupted, InvalidCommand, LoadLog, NotAvailable, NotReady, Pause, Play, Rerun, Reset, ResetParams, Seek, SetParams, SetSpeed, StepBack, StepForward
from bevpf_core.config import FilterConfig
from bevpf_core.evaluation.trajectory import read_csv
from bevpf_core.localization.runner import CSV_COLUMNS
from bevpf_core.localization.search_region import SearchRegion

TIMEOUT_S = 60.0
NUM_PARTICLES = 32  # conftest's console_config


def run(session, command):
    return session.submit(command).result(TIMEOUT_S)


def start_at_gt(session, **kwargs):
    gt = session.snapshot().frame.gt_pose_utm
    return run(session, Initialise(tuple(float(v) for v in gt), **kwargs))


def steps(session, n):
    snap = None
    for _ in range(n):
        snap = run(session, StepForward())
    return snap


def test_initialise_then_steps_give_snapshots_in_order(make_session, console_config):
    assert console_config.filter.num_particles == NUM_PARTICLES
    session = make_session()
    first = session.snapshot()
    assert first.status == "idle" and first.frame_index is None and first.result is None
    assert first.num_frames > 20 and first.frame.index == 0 and first.cursor_frame == 0
    snap = start_at_gt(session)
    assert snap.status == "ready" and snap.frame_index == 0 and snap.init_frame == 0
    assert snap.version > first.version and "initialised at frame 0" in snap.message
    assert snap.result.particles.num_particles == NUM_PARTICLES
    snap = steps(session, 3)
    assert snap.frame_index == 3 and snap.frame.index == 3 and snap.timestamp_s == snap.frame.timestamp_s
    h = snap.history
    assert list(h.frame) == [0, 1, 2, 3] and h.est_utm.shape == (4, 3) and h.csv.shape == (4, len(CSV_COLUMNS))
    # The tiny random network does not localise, but the filter starts on the ground truth.
    assert np.all(h.error_m < 5.0) and np.isfinite(h.odom_utm).all() and np.isfinite(h.gps_utm).all()
    np.testing.assert_allclose(h.odom_utm[0], h.gt_utm[0], atol=1e-6)  # dead reckoning starts at the init pose
    assert not h.est_utm.flags.writeable and snap.aerial is not None
    assert snap.result.observation is not None and snap.result.observation.bev.G.ndim == 4


def test_step_back_restores_the_exact_state_and_the_next_step_repeats(make_session):
    session = make_session(observation_keep=2)
    start_at_gt(session)
    states = [session.snapshot()]
    for _ in range(6):
        states.append(run(session, StepForward()))
    for k in (5, 4, 3, 2):
        snap = run(session, StepBack())
        assert snap.frame_index == k
        assert torch.equal(snap.result.particles.poses, states[k].result.particles.poses)
        assert torch.equal(snap.result.particles.log_weights, states[k].result.particles.log_weights)
        np.testing.assert_array_equal(snap.result.pose_utm, states[k].result.pose_utm)
        assert snap.aerial is states[k].aerial  # the crop the frame was scored on
    # Frame 2 kept no observation (only the last 2 do): it is recomputed, identically.
    assert torch.equal(snap.result.observation.bev.G, states[2].result.observation.bev.G)
    assert len(snap.history) == 3
    for k in (3, 4):
        again = run(session, StepForward())
        assert torch.equal(again.result.particles.poses, states[k].result.particles.poses)
        assert torch.equal(again.result.particles.log_weights, states[k].result.particles.log_weights)
        np.testing.assert_array_equal(again.result.covariance, states[k].result.covariance)


def test_seek_forward_steps_and_seek_back_restores(make_session):
    session = make_session()
    n = session.snapshot().num_frames
    snap = run(session, Seek(frame=5))  # not initialised: only the cursor moves
    assert snap.frame_index is None and snap.cursor_frame == 5 and snap.frame.index == 5
    snap = start_at_gt(session)
    assert snap.init_frame == 5 and snap.frame_index == 5
    progress = []
    unsubscribe = session.subscribe(lambda s: progress.append(s.progress))
    snap = run(session, Seek(frame=12))
    unsubscribe()
    assert snap.frame_index == 12 and snap.progress is None and list(snap.history.frame) == list(range(5, 13))
    assert (3, 7) in progress and (6, 7) in progress  # the seek reported how far it was
    mark = snap.result.particles.poses
    back = run(session, Seek(frame=7))
    assert back.frame_index == 7 and len(back.history) == 3
    forward = run(session, Seek(frame=12))  # restores the kept state ahead: the same tensors
    assert forward.frame_index == 12 and forward.result.particles.poses is mark
    stamps = forward.history.t
    by_time = run(session, Seek(time_s=float(stamps[2] - session.snapshot().log_start_s)))
    assert by_time.frame_index == 7
    with pytest.raises(InvalidCommand, match="exactly one of frame and time_s"):
        run(session, Seek(frame=3, time_s=1.0))
    with pytest.raises(InvalidCommand, match=f"outside the log's frames 0 … {n - 1}"):
        run(session, Seek(frame=n))
    with pytest.raises(InvalidCommand, match="time_s"):
        run(session, Seek(time_s=-5.0))
    with pytest.raises(NotReady, match="before frame 5, where the filter was initialised"):
        run(session, Seek(frame=2))


def test_parameters_apply_from_the_next_step_inside_the_filter(make_session):
    session = make_session()
    run(session, SetParams({"ess_threshold_frac": 0.0}))  # never resample: the prior of step k is the result of k-1
    start_at_gt(session)
    before = steps(session, 2)
    snap_a = run(session, StepForward())
    tau_a = before.params.tau_s
    snap = run(session, SetParams({"tau_s": 4.0 * tau_a}))
    assert snap.params.tau_s == 4.0 * tau_a and snap.config_params.tau_s == tau_a
    assert snap.frame_index == 3 and "tau_s" in snap.events[-1]
    snap_b = run(session, Rerun())
    assert snap_b.frame_index == 3 and not snap_b.result.step_info.resampled
    # Same prediction (same generator state), likelihood scaled by 1/τ: the centred log-weight
    # changes of the two runs are in the ratio τ_a / τ_b.
    prior = before.result.particles.log_weights.double()
    assert torch.equal(snap_a.result.particles.poses, snap_b.result.particles.poses)
    d_a = snap_a.result.particles.log_weights.double() - prior
    d_b = snap_b.result.particles.log_weights.double() - prior
    d_a, d_b = d_a - d_a.mean(), d_b - d_b.mean()
    assert float(d_a.abs().max()) > 1e-3
    torch.testing.assert_close(d_b * 4.0, d_a, atol=2e-4, rtol=1e-3)
    # A new particle count applies at once (the cloud is resampled) and steps keep it.
    snap = run(session, SetParams({"num_particles": 48, "ess_threshold_frac": 1.0}))
    assert snap.params.num_particles == 48
    snap = run(session, StepForward())
    assert snap.result.particles.num_particles == 48 and snap.result.step_info.ess_threshold == pytest.approx(48.0)
    snap = run(session, ResetParams())
    assert snap.params == snap.config_params
    assert run(session, StepForward()).result.particles.num_particles == NUM_PARTICLES
    # The export is a complete filter config with the live values.
    run(session, SetParams({"gamma": 3.5}))
    exported = FilterConfig.model_validate(yaml.safe_load(session.params_yaml()))
    assert exported == session.snapshot().params and exported.gamma == 3.5


def test_rerun_with_unchanged_parameters_repeats_the_frame_exactly(make_session):
    session = make_session()
    start_at_gt(session)
    first = run(session, Rerun())  # at the initialisation frame: the initialisation again
    assert first.frame_index == 0 and first.init_frame == 0
    snap = steps(session, 2)
    again = run(session, Rerun())
    assert again.frame_index == 2
    assert torch.equal(again.result.particles.poses, snap.result.particles.poses)
    np.testing.assert_array_equal(again.history.csv, snap.history.csv)


def test_a_parameter_change_drops_the_states_ahead(make_session):
    session = make_session()
    start_at_gt(session)
    ahead = steps(session, 6)
    run(session, Seek(frame=2))
    run(session, SetParams({"tau_s": 0.25}))
    snap = run(session, Seek(frame=6))  # recomputed with the new τ_s, not restored
    assert snap.frame_index == 6
    assert not torch.equal(snap.result.particles.log_weights, ahead.result.particles.log_weights)


def test_bad_commands_fail_through_the_future_and_the_worker_keeps_running(make_session, console_world):
    session = make_session()
    with pytest.raises(NotReady, match="initialise the pose first"):
        run(session, StepForward())
    snap = session.snapshot()
    assert snap.status == "error" and "StepForward" in snap.message
    with pytest.raises(ValueError, match="outside the map's bounds"):
        run(session, Initialise((0.0, 0.0, 0.0)))
    with pytest.raises(InvalidCommand, match="finite"):
        run(session, Initialise((math.nan, 1.0, 0.0)))
    with pytest.raises(InvalidCommand, match="sigma_xy_m"):
        run(session, Initialise((603100.0, 4478900.0, 0.0), sigma_xy_m=-1.0))
    with pytest.raises(InvalidCommand, match="unknown parameter 'bogus'"):
        run(session, SetParams({"bogus": 1}))
    with pytest.raises(InvalidCommand, match="parameter 'num_particles'"):
        run(session, SetParams({"num_particles": 0}))
    with pytest.raises(InvalidCommand, match="speed factor"):
        run(session, SetSpeed(0.0))
    with pytest.raises(InvalidCommand, match=r"the search region \(disc of 50 m around \(0.0, 0.0\), UTM\) lies "
                                             r"outside the map \(UTM x 603"):
        run(session, GlobalLocalise(SearchRegion.disc((0.0, 0.0), 50.0)))
    with pytest.raises(NotReady, match="not initialised"):
        run(session, Play())
    with pytest.raises(InvalidCommand, match="outside the data root"):
        run(session, LoadLog(console_world / "aerial.tif"))
    with pytest.raises(FileNotFoundError, match="no such log"):
        run(session, LoadLog("route_99"))
    with pytest.raises(TypeError, match="not a console command"):
        session.submit("step")
    assert session.snapshot().params == session.snapshot().config_params
    snap = start_at_gt(session)
    assert snap.status == "ready" and session.worker_alive
    with pytest.raises(NotReady, match="frame 0, where the filter was initialised"):
        run(session, StepBack())
    assert run(session, StepForward()).frame_index == 1


def test_play_runs_at_the_log_rate_times_speed_and_pause_stops(make_session):
    """On a fake clock: frames are processed exactly when the log's stamps × speed make them due, no sooner."""

    class FakeClock:
        now = 1000.0

        def __call__(self) -> float:
            return self.now

    clock = FakeClock()
    session = make_session(clock=clock)
    start_at_gt(session)
    log_rate = session.snapshot().log_rate_hz
    speed = 4.0
    run(session, SetSpeed(speed))
    snap = run(session, Play())
    assert snap.playing and snap.status == "playing"
    k0 = snap.frame_index
    time.sleep(1.5)  # longer than the worker ever waits: nothing is due on the frozen clock
    assert session.snapshot().frame_index == k0
    for i in range(1, 4):  # one frame interval of the log ÷ speed at a time: one more frame is due each time
        clock.now += 1.0 / (log_rate * speed)
        deadline = time.monotonic() + TIMEOUT_S
        while session.snapshot().frame_index < k0 + i and time.monotonic() < deadline:
            time.sleep(0.02)
        assert session.snapshot().frame_index == k0 + i
    time.sleep(1.5)
    assert session.snapshot().frame_index == k0 + 3  # and the fourth is not due yet
    snap = run(session, Pause())
    assert not snap.playing and snap.status == "ready" and "paused" in snap.message
    clock.now += 10.0
    time.sleep(1.2)
    assert session.snapshot().frame_index == k0 + 3  # paused: nothing more, however late it is


def test_playing_to_the_end_and_a_seek_interrupted_by_another_command(make_session):
    session = make_session()
    n = session.snapshot().num_frames
    run(session, Seek(frame=n - 4))
    start_at_gt(session)
    run(session, SetSpeed(100.0))
    run(session, Play())
    deadline = time.monotonic() + TIMEOUT_S
    while session.snapshot().playing and time.monotonic() < deadline:
        time.sleep(0.05)
    snap = session.snapshot()
    assert snap.status == "at_end" and snap.frame_index == n - 1
    with pytest.raises(NotReady, match="last of the log"):
        run(session, StepForward())
    run(session, Reset())
    run(session, Seek(frame=0))
    start_at_gt(session)
    seeking = session.submit(Seek(frame=n - 1))
    reached = threading.Event()
    unsubscribe = session.subscribe(lambda s: reached.set() if s.progress and s.progress[0] >= 2 else None)
    assert reached.wait(TIMEOUT_S)
    unsubscribe()
    paused = run(session, Pause())
    with pytest.raises(Interrupted, match=f"seek to frame {n - 1} stopped at frame"):
        seeking.result(TIMEOUT_S)
    assert 2 <= paused.frame_index < n - 1 and paused.progress is None


def test_reset_and_load_log(make_session, console_world):
    session = make_session()
    start_at_gt(session)
    steps(session, 3)
    snap = run(session, Reset())
    assert snap.status == "idle" and snap.frame_index is None and snap.cursor_frame == 3 and len(snap.history) == 0
    again = start_at_gt(session)
    assert again.init_frame == 3
    logs = session.list_logs()
    assert [entry["path"] for entry in logs] == ["route_00", "route_01"]
    assert all(entry["kind"] == "ros2 bag" and entry["size_bytes"] > 0 for entry in logs)
    snap = run(session, LoadLog("route_01"))
    assert snap.log_name == "route_01" and snap.status == "idle" and snap.frame.index == 0
    assert snap.num_frames == len(read_log_stamps(console_world / "bags" / "route_01"))


def read_log_stamps(path):
    from bevpf_core.data.rosbag_reader import BagLog

    with BagLog.open(path) as log:
        return log.timestamps_s


def test_trajectory_csv_and_report(make_session, tmp_path):
    session = make_session()
    start_at_gt(session)
    snap = steps(session, 4)
    path = tmp_path / "trajectory.csv"
    path.write_text(session.trajectory_csv(snap))
    traj = read_csv(path)
    np.testing.assert_array_equal(traj.t_s, snap.history.t)
    np.testing.assert_array_equal(traj.xy, snap.history.est_utm[:, :2])
    assert tuple(traj.extras) == CSV_COLUMNS[4:]
    report = session.report_markdown(snap)
    assert "# bevpf console session report" in report and "route_00" in report
    err = snap.history.error_m
    assert f"| estimate | 5 | {math.sqrt(float(np.mean(err**2))):.3f} |" in report
    assert "| dead reckoning | 5 |" in report and "| tau_s |" in report and "initialised at frame 0" in report
    assert "States kept from frame 0" in report and session.history_nbytes() > 0


def test_history_is_bounded(make_session):
    session = make_session(history_limit=5)
    start_at_gt(session)
    snap = steps(session, 8)
    assert snap.earliest_frame == 4 and len(snap.history) == 9  # the trajectory is kept whole
    assert run(session, Seek(frame=4)).frame_index == 4
    with pytest.raises(NotReady, match="only the last 5 states are kept"):
        run(session, StepBack())


def test_global_localise_searches_the_gps_prior_and_starts_from_its_modes(make_session):
    session = make_session()
    assert session.global_localise_available
    run(session, Seek(frame=4))
    seen: list = []
    session.subscribe(seen.append)
    snap = run(session, GlobalLocalise())  # auto: the GPS fix's 3σ disc (at least 30 m)
    assert snap.frame_index == 4 and snap.init_frame == 4 and snap.status == "ready" and snap.progress is None
    assert "global localisation at frame 4 in the disc of 30 m around" in snap.message
    assert "GPS fix, 3σ" in snap.message
    assert snap.result.particles.num_particles == NUM_PARTICLES and not snap.result.step_info.predicted
    searching = [s for s in seen if s.progress is not None]
    assert searching and all("encoding the region's map features" in s.message for s in searching)
    assert searching[-1].progress[0] == searching[-1].progress[1] > 0  # (tiles done, tiles needed)
    # The modes lie in the disc around the fix; the particles are spread around them.
    fix = snap.frame.gps.xy_utm
    assert float(np.hypot(*(snap.result.pose_utm[:2] - fix))) < 30.0 + 3.0
    # Dead reckoning is anchored at the first estimate.
    np.testing.assert_allclose(snap.history.odom_utm[0], snap.history.est_utm[0], atol=1e-6)
    assert run(session, StepForward()).frame_index == 5
    # A typed region: a box around the ground truth; the whole (small) map.
    gt = snap.frame.gt_pose_utm
    boxed = run(session, GlobalLocalise(SearchRegion.box(gt[:2] - 15.0, gt[:2] + 15.0)))
    assert boxed.frame_index == 5 and "in the box x" in boxed.message
    assert np.all(np.abs(boxed.result.particles.poses[:, :2].double().mean(0).numpy()
                         - session.geomap.utm_to_local(gt[:2])) < 15.0 + 5.0)
    whole = run(session, GlobalLocalise(SearchRegion.whole_map()))
    assert "global localisation at frame 5 in the whole map: " in whole.message
    assert run(session, Rerun()).frame_index == 5  # the same search again: its tiles are cached


def test_global_localise_refuses_regions_it_cannot_search(make_session, console_config, console_world,
                                                          console_checkpoint):
    from app.console.session import ConsoleSession
    from bevpf_core.data.frame import FrameList
    from bevpf_core.data.loginfo import open_log

    session = make_session(whole_map_max_km2=0.01)  # the 0.04 km² test map counts as large
    with pytest.raises(InvalidCommand, match=r"the map is 0.04 km²: give a region .* limited to 0.01 km²"):
        run(session, GlobalLocalise(SearchRegion.whole_map()))
    assert session.worker_alive and session.snapshot().status == "error"
    bag = open_log(console_world / "bags" / "route_00", console_config.source)
    frames = [dataclasses.replace(bag[i], gps=None) for i in range(6)]
    bag.close()
    with ConsoleSession.open(console_config, FrameList(frames, metadata={"name": "no_gps"}), console_checkpoint,
                             whole_map_max_km2=0.01) as no_gps:
        with pytest.raises(InvalidCommand, match=r"no GPS fix at frame 0, and the map is 0.04 km²: give a region"):
            run(no_gps, GlobalLocalise())
        with pytest.raises(NotReady, match="no GPS fix at frame 0 .* give a region: a radius around a position"):
            run(no_gps, GlobalLocalise("gps"))
    no_gps_log = FrameList(frames, metadata={"name": "no_gps"})
    with ConsoleSession.open(console_config, no_gps_log, console_checkpoint) as small:
        assert "in the whole map: " in run(small, GlobalLocalise()).message  # auto: a small map, whole
    retrieval = make_session(method="retrieval")
    assert not retrieval.global_localise_available
    with pytest.raises(NotAvailable, match="global localisation needs the BEV-Patch-PF method"):
        run(retrieval, GlobalLocalise())


def test_a_global_localisation_resumes_from_the_journal_exactly(make_session, tmp_path):
    journal = tmp_path / "journal"
    first = make_session(journal_dir=journal)
    run(first, GlobalLocalise())
    steps(first, 2)
    expected = first.snapshot().history.est_utm.copy()
    first.close()
    again = make_session(journal_dir=journal)
    deadline = time.monotonic() + TIMEOUT_S
    while again.snapshot().resumed is None and time.monotonic() < deadline:
        time.sleep(0.05)
    snap = again.snapshot()
    assert "every estimate identical to the journal's" in snap.resumed and snap.frame_index == 2
    np.testing.assert_array_equal(snap.history.est_utm, expected)


def test_a_dataset_lists_and_opens_exactly_its_recordings_on_the_map(make_session, console_world, tmp_path):
    from app.console.commands import InvalidCommand
    from bevpf_core.data.dataset import DatasetSpec, MapSpec, RecordingSpec, load_dataset

    # A dataset elsewhere whose recordings are the world's bags: one on this map, one on another map.
    (tmp_path / "other.tif").write_bytes((console_world / "aerial.tif").read_bytes())
    DatasetSpec(name="mine", maps={"here": MapSpec(path=str(console_world / "aerial.tif")),
                                   "there": MapSpec(path="other.tif")},
                recordings=[RecordingSpec(name="drive_b", path=str(console_world / "bags" / "route_01"), map="here",
                                          split="unseen_test"),
                            RecordingSpec(name="drive_c", path=str(console_world / "bags" / "route_00"), map="there",
                                          split="train")]).save(tmp_path / "dataset.yaml")
    session = make_session(dataset=load_dataset(tmp_path), data_root=tmp_path)
    assert [(e["path"], e["split"], e["kind"]) for e in session.list_logs()] == [("drive_b", "unseen_test", "recording")]
    snap = run(session, LoadLog("drive_b"))
    assert snap.num_frames == len(read_log_stamps(console_world / "bags" / "route_01"))
    for name in ("drive_c", str(console_world / "bags" / "route_00"), "../bags/route_00"):  # another map; not listed
        with pytest.raises(InvalidCommand, match="not a recording of dataset 'mine' on this map"):
            run(session, LoadLog(name))
