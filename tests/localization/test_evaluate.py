"""The evaluation over a world: the plan, resuming, the aggregation math, the targets, the report files.

A 200 m world with one short route per split and a tiny random-weight network: the numbers are
plumbing, not accuracy; the aggregation is checked against results.csv and against hand-made errors.
"""

from __future__ import annotations

import csv
import json
import math
import shutil

import numpy as np
import pytest
import torch

from bevpf_core.config import ConfigError
from bevpf_core.config.schema import BevpfConfig
from bevpf_core.data.dataset import DatasetError
from bevpf_core.evaluation.metrics import AteResult
from bevpf_core.localization.eval_report import format_splits_markdown, write_report
from bevpf_core.localization.eval_statistics import (
    MeanStd,
    RunRecord,
    Targets,
    aggregate_routes,
    aggregate_splits,
    evaluate_targets,
)
from bevpf_core.localization.evaluate import (
    EvalSpec,
    MethodSettings,
    plan_runs,
    run_evaluation,
    select_routes,
)
from bevpf_core.localization.runner import METHODS as RUNNER_METHODS

FRAMES = 5
METHODS = ("bevpf", "retrieval", "dead_reckoning", "gps")


@pytest.fixture(scope="module")
def eval_world(tmp_path_factory):
    """A 200 m world with one 25–30 m route in each split (train, seen_test, unseen_test)."""
    from bevpf_core.data.world.generate import generate_world
    from bevpf_core.data.world.presets import WorldConfig, preset

    values = preset("small").model_dump()
    values.update(name="evaluate_test", size_m=(200.0, 200.0))
    values["trails"].update(node_spacing_m=40.0, max_edge_m=100.0)
    values["drive"].update(num_train=1, num_seen_test=1, num_unseen_test=1, length_m=(25.0, 30.0))
    out = tmp_path_factory.mktemp("evaluate") / "world"
    generate_world(WorldConfig.model_validate(values), 0, out, workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def tiny_checkpoint(tiny_model_config, tmp_path_factory):
    """The tiny network with seeded random weights, as a weights export of the training checkpoint format."""
    from bevpf_core.networks.model import seeded_model
    from bevpf_core.training.checkpoint import CHECKPOINT_FORMAT

    net = seeded_model(tiny_model_config())
    path = tmp_path_factory.mktemp("evaluate_ckpt") / "tiny.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "kind": "weights", "model_config": net.config.model_dump(mode="json"),
                "model": net.state_dict()}, path)
    return path


@pytest.fixture(scope="module")
def config(eval_world):
    base = BevpfConfig()
    return base.model_copy(update={
        "map": base.map.model_copy(update={"path": eval_world / "aerial.tif"}),
        "filter": base.filter.model_copy(update={"num_particles": 24}),
    })


def _spec(eval_world, checkpoint, **changes):
    values = dict(manifest_path=eval_world / "dataset.yaml", model_path=checkpoint, methods=METHODS, seeds=2,
                  stop=FRAMES)
    values.update(changes)
    return EvalSpec(**values)


@pytest.fixture(scope="module")
def evaluation(eval_world, tiny_checkpoint, config, tmp_path_factory):
    """One evaluation of the four methods, two seeds, the first frames of each route; and its report."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        out = tmp_path_factory.mktemp("evaluation") / "eval"
        result = run_evaluation(_spec(eval_world, tiny_checkpoint), config, out, progress=False, plot_runs=False)
        written = write_report(result, command="bevpf eval (test)")
    finally:
        torch.set_num_threads(threads)
    return result, written


def _read_csv(path):
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


# ------------------------------------------------------------------------------------------ the plan


@pytest.mark.slow
def test_the_plan_is_seed_major_and_runs_deterministic_methods_once(eval_world, tiny_checkpoint, tmp_path):
    from bevpf_core.data.dataset import load_dataset

    dataset = load_dataset(eval_world)
    spec = _spec(eval_world, tiny_checkpoint, seeds=3)
    routes = select_routes(dataset, spec.splits, None)
    plan = plan_runs(spec, dataset, routes, BevpfConfig(), tmp_path)
    assert len(plan) == len(routes) * (2 * 3 + 2)
    assert [r.seed for r in plan] == sorted(r.seed for r in plan)
    assert {(r.method, r.seed) for r in plan if r.method in ("dead_reckoning", "gps")} == {
        ("dead_reckoning", 0), ("gps", 0)}
    run = plan[0]
    assert run.out_dir == tmp_path / "runs" / routes[0].name / "bevpf" / "seed0"
    assert run.run_spec.log_path == (eval_world / routes[0].path).resolve() and run.run_spec.stop == FRAMES
    assert run.config.map.path == (eval_world / "aerial.tif").resolve()
    # A recording's own frame range in the dataset; --frames counts from its first frame.
    ranged = plan_runs(spec, dataset, routes, BevpfConfig(), tmp_path, {routes[0].name: (10, 500)})
    assert (ranged[0].run_spec.start, ranged[0].run_spec.stop) == (10, 10 + FRAMES)
    assert next(r for r in plan if r.method == "gps").run_spec.model_path is None
    assert not any(r.run_spec.recovery for r in plan)
    recovering = plan_runs(_spec(eval_world, tiny_checkpoint, recovery=True), dataset, routes, BevpfConfig(), tmp_path)
    assert {r.method for r in recovering if r.run_spec.recovery} == {"bevpf"}


@pytest.mark.slow
def test_route_and_method_selection_errors_list_the_known_names(eval_world, tiny_checkpoint):
    from bevpf_core.data.dataset import load_dataset

    manifest = load_dataset(eval_world)
    with pytest.raises(ValueError, match=r"unknown 'kalman'; known: bevpf, dead_reckoning, retrieval, gps"):
        _spec(eval_world, tiny_checkpoint, methods=("bevpf", "kalman"))
    with pytest.raises(ValueError, match=r"split\(s\) 'test' have no recordings \(its splits: train, seen_test, unseen_test\)"):
        select_routes(manifest, ("test",), None)
    with pytest.raises(ValueError, match="--model is required for the methods bevpf"):
        _spec(eval_world, None, methods=("bevpf", "gps"))
    with pytest.raises(ValueError, match="--seeds must be ≥ 1"):
        _spec(eval_world, tiny_checkpoint, seeds=0)
    known = r"known: route_00 \(train\), route_01 \(seen_test\), route_02 \(unseen_test\)"
    with pytest.raises(ValueError, match=r"unknown recording\(s\) 'route_09'; " + known):
        select_routes(manifest, ("train", "seen_test", "unseen_test"), ("route_09",))
    with pytest.raises(ValueError, match=r"route_01 \(seen_test\) not in the selected splits train"):
        select_routes(manifest, ("train",), ("route_01",))
    assert [r.name for r in select_routes(manifest, ("unseen_test", "train"), None)] == ["route_00", "route_02"]


@pytest.mark.slow
def test_a_missing_bag_or_checkpoint_is_named(eval_world, tiny_checkpoint, config, tmp_path):
    broken = tmp_path / "world"
    broken.mkdir()
    shutil.copy(eval_world / "dataset.yaml", broken / "dataset.yaml")
    shutil.copy(eval_world / "aerial.tif", broken / "aerial.tif")
    spec = _spec(broken, tiny_checkpoint)
    with pytest.raises(DatasetError, match=f"recording 'route_00', field 'path': {broken.resolve() / 'bags' / 'route_00'} not found"):
        run_evaluation(spec, config, tmp_path / "out", progress=False)
    with pytest.raises(FileNotFoundError, match="--model .*nope.pt: no such checkpoint"):
        run_evaluation(_spec(eval_world, tmp_path / "nope.pt"), config, tmp_path / "out", progress=False)
    with pytest.raises(DatasetError, match="no dataset manifest there"):
        run_evaluation(_spec(tmp_path / "empty", tiny_checkpoint), config, tmp_path / "out", progress=False)


@pytest.mark.slow
def test_each_method_runs_with_its_own_settings_and_the_spec_keeps_them(eval_world, tiny_checkpoint, tmp_path):
    from bevpf_core.data.dataset import load_dataset

    dataset = load_dataset(eval_world)
    own = {"retrieval": ("filter.tau_s=0.7",), "bevpf": ("filter.num_particles=16",)}
    spec = _spec(eval_world, tiny_checkpoint, method_overrides=own)
    base = BevpfConfig()
    plan = plan_runs(spec, dataset, select_routes(dataset, None, None), base, tmp_path)
    assert {(r.method, r.config.filter.tau_s, r.config.filter.num_particles) for r in plan} == {
        ("bevpf", base.filter.tau_s, 16), ("retrieval", 0.7, base.filter.num_particles),
        ("dead_reckoning", base.filter.tau_s, base.filter.num_particles),
        ("gps", base.filter.tau_s, base.filter.num_particles)}
    # The settings travel with the spec (a shard marker's), and an older spec without them has none.
    assert EvalSpec.from_dict(spec.to_dict()) == spec
    older = spec.to_dict()
    del older["method_overrides"]
    assert EvalSpec.from_dict(older).method_overrides == {}


def test_a_method_setting_is_checked_and_names_the_method(eval_world, tiny_checkpoint):
    with pytest.raises(ValueError, match=r"'gps' is not one of the methods evaluated \(bevpf, dead_reckoning\)"):
        _spec(eval_world, tiny_checkpoint, methods=("bevpf", "dead_reckoning"), method_overrides={"gps": ()})
    with pytest.raises(ConfigError, match=r"^retrieval: 'filter.tau=1': unknown key 'filter.tau'$"):
        _spec(eval_world, tiny_checkpoint, method_overrides={"retrieval": ("filter.tau=1",)})
    with pytest.raises(ConfigError, match=r"^retrieval: 'filter.tau_s=-1': key 'filter.tau_s': Input should be greater than 0"):
        _spec(eval_world, tiny_checkpoint, method_overrides={"retrieval": ("filter.tau_s=-1",)})
    with pytest.raises(ConfigError, match=r"bevpf: 'map.res_m_per_px=0.5': a method's own setting is one of "
                                          r"filter\.\*, global_init\.\*, recovery\.\*, model\.score_normalization"):
        _spec(eval_world, tiny_checkpoint, method_overrides={"bevpf": ("map.res_m_per_px=0.5",)})
    assert set(MethodSettings.model_fields) == set(RUNNER_METHODS)  # a file may set every method, no other
    assert MethodSettings.model_validate({"retrieval": {"filter.tau_s": 1.0}}).overrides() == {
        "retrieval": ("filter.tau_s=1.0",)}
    with pytest.raises(ValueError, match="filter.tau_ss"):
        MethodSettings.model_validate({"retrieval": {"filter.tau_ss": 1.0}})
    with pytest.raises(ValueError, match="kalman"):
        MethodSettings.model_validate({"kalman": {"filter.tau_s": 1.0}})


# ------------------------------------------------------------------------------------ one evaluation


@pytest.mark.slow
def test_the_report_has_one_row_per_run_route_and_split(evaluation):
    result, written = evaluation
    out = result.out_dir
    routes = [r.name for r in result.routes]
    assert routes == ["route_00", "route_01", "route_02"]
    results = _read_csv(out / "results.csv")
    assert len(results) == 3 * (2 * 2 + 2) == len(result.records)
    assert {(r["route"], r["method"], r["seed"]) for r in results} == {
        (route, m, str(s)) for route in routes for m in METHODS
        for s in ((0, 1) if m in ("bevpf", "retrieval") else (0,))}
    assert all(int(r["poses"]) == FRAMES or r["method"] == "gps" for r in results)
    table = _read_csv(out / "table_routes.csv")
    assert [(r["route"], r["method"]) for r in table] == [(route, m) for route in routes for m in METHODS]
    splits = _read_csv(out / "table_splits.csv")
    assert [(r["split"], r["method"]) for r in splits] == [
        (s, m) for s in ("train", "seen_test", "unseen_test") for m in METHODS]
    for name in ("table_routes.md", "table_splits.md", "summary.json", "cdf.png", "trajectories_train.png",
                 "trajectories_seen_test.png", "trajectories_unseen_test.png"):
        assert written[name].is_file() and written[name].stat().st_size > 0, name
    markdown = (out / "table_routes.md").read_text()
    assert "| method | route_00 (train) | route_01 (seen_test) | route_02 (unseen_test) |" in markdown
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"] == {"planned": 18, "ran": 18, "skipped": 0}
    assert [t["name"] for t in summary["targets"]][0] == "unseen_test ATE"


@pytest.mark.slow
def test_each_record_agrees_with_its_run_summary(evaluation):
    result, _ = evaluation
    for record in result.records:
        summary = json.loads((record.run_dir / "summary.json").read_text())
        assert record.ate.rmse_m == pytest.approx(summary["ate"]["position_m"]["rmse"], rel=1e-9, abs=1e-9)
        assert record.ate.max_m == pytest.approx(summary["ate"]["position_m"]["max"], rel=1e-9, abs=1e-9)


@pytest.mark.slow
def test_mean_and_std_over_seeds_follow_from_results_csv(evaluation):
    result, _ = evaluation
    rows = _read_csv(result.out_dir / "results.csv")
    table = {(r["route"], r["method"]): r for r in _read_csv(result.out_dir / "table_routes.csv")}
    splits = {(r["split"], r["method"]): r for r in _read_csv(result.out_dir / "table_splits.csv")}
    for route, method in [("route_00", "bevpf"), ("route_02", "retrieval")]:
        for metric in ("ate_rmse_m", "ate_max_m", "heading_rmse_deg"):
            values = [float(r[metric]) for r in rows if (r["route"], r["method"]) == (route, method)]
            assert len(values) == 2
            assert float(table[(route, method)][f"{metric}_mean"]) == pytest.approx((values[0] + values[1]) / 2)
            # Sample std of two values: |a − b| / √2.
            std = float(table[(route, method)][f"{metric}_std"])
            assert std == pytest.approx(abs(values[0] - values[1]) / math.sqrt(2))
    gps = table[("route_01", "gps")]
    assert gps["seeds"] == "1" and gps["ate_rmse_m_std"] == "nan"
    # One route per split: the split's ATE is that route's.
    assert float(splits[("unseen_test", "bevpf")]["ate_rmse_m_mean"]) == pytest.approx(
        float(table[("route_02", "bevpf")]["ate_rmse_m_mean"]))
    dr = float(splits[("seen_test", "dead_reckoning")]["ate_rmse_m_mean"])
    pf = float(splits[("seen_test", "bevpf")]["ate_rmse_m_mean"])
    assert float(splits[("seen_test", "bevpf")]["ratio_vs_dead_reckoning"]) == pytest.approx(dr / pf)


@pytest.mark.slow
def test_a_second_evaluation_skips_finished_runs_and_runs_only_new_ones(evaluation, eval_world, tiny_checkpoint,
                                                                        config):
    result, _ = evaluation
    out = result.out_dir
    before = {r.run_dir: (r.run_dir / "trajectory.csv").stat().st_mtime_ns for r in result.records}
    again = run_evaluation(_spec(eval_world, tiny_checkpoint), config, out, progress=False, plot_runs=False)
    assert again.run_count == {"planned": 18, "ran": 0, "skipped": 18}
    assert {r.run_dir: (r.run_dir / "trajectory.csv").stat().st_mtime_ns for r in again.records} == before
    assert [r.ate.rmse_m for r in again.records] == [r.ate.rmse_m for r in result.records]

    # A third seed runs the particle filters once more per route; a run without its summary runs again.
    (out / "runs" / "route_01" / "gps" / "seed0" / "summary.json").unlink()
    more = run_evaluation(_spec(eval_world, tiny_checkpoint, seeds=3, routes=("route_01", "route_02")), config, out,
                          progress=False, plot_runs=False)
    assert more.run_count == {"planned": 2 * 2 * 3 + 2 * 2, "ran": 2 * 2 + 1, "skipped": 11}
    # A method's own setting reruns that method's runs only, and is in their fingerprint.
    own = run_evaluation(_spec(eval_world, tiny_checkpoint, routes=("route_00",),
                               method_overrides={"retrieval": ("filter.tau_s=0.5",)}),
                         config, out, progress=False, plot_runs=False)
    assert own.run_count == {"planned": 6, "ran": 2, "skipped": 4}
    assert {r.method for r in own.records if not r.skipped} == {"retrieval"}
    fingerprint = json.loads((out / "runs" / "route_00" / "retrieval" / "seed1" / "eval_run.json").read_text())
    assert fingerprint["fingerprint"]["config"]["filter"]["tau_s"] == 0.5
    # Another config is another run.
    other = config.model_copy(update={"filter": config.filter.model_copy(update={"num_particles": 16})})
    changed = run_evaluation(_spec(eval_world, tiny_checkpoint, methods=("dead_reckoning",), routes=("route_00",)),
                             other, out, progress=False, plot_runs=False)
    assert changed.run_count["ran"] == 1


@pytest.mark.slow
def test_a_record_from_older_code_matches_when_the_new_fields_are_at_their_defaults(evaluation, eval_world,
                                                                                    tiny_checkpoint, config):
    result, _ = evaluation
    spec = _spec(eval_world, tiny_checkpoint, methods=("gps",), routes=("route_00",))
    record_path = result.out_dir / "runs" / "route_00" / "gps" / "seed0" / "eval_run.json"
    record = json.loads(record_path.read_text())
    # Written before RunSpec had `recovery` and the config a `recovery` section (both at their defaults now).
    del record["fingerprint"]["run"]["recovery"]
    del record["fingerprint"]["config"]["recovery"]
    record_path.write_text(json.dumps(record))
    assert run_evaluation(spec, config, result.out_dir, progress=False, plot_runs=False).run_count["skipped"] == 1
    # A missing field whose current value is not its default is another run (stop = 5, default None).
    record = json.loads(record_path.read_text())
    del record["fingerprint"]["run"]["stop"]
    record_path.write_text(json.dumps(record))
    assert run_evaluation(spec, config, result.out_dir, progress=False, plot_runs=False).run_count["ran"] == 1
    assert "stop" in json.loads(record_path.read_text())["fingerprint"]["run"]


# ------------------------------------------------------------------------------- aggregation by hand


def _record(route, split, method, seed, errors_m, tmp_path):
    e = np.asarray(errors_m, dtype=np.float64)
    result = AteResult.from_errors(np.arange(e.size, dtype=np.float64), e, np.zeros(e.size))
    return RunRecord(route=route, split=split, method=method, seed=seed, run_dir=tmp_path, ate=result,
                     frames=e.size, rows=e.size, wall_s=1.0, ms_per_frame=10.0, skipped=False)


def test_split_aggregation_means_over_routes_then_seeds_and_pools_every_pose(tmp_path):
    r = lambda route, method, seed, e: _record(route, "unseen_test", method, seed, e, tmp_path)  # noqa: E731
    records = [
        r("a", "bevpf", 0, [1.0, 1.0]),          # RMSE 1
        r("b", "bevpf", 0, [3.0, 3.0, 3.0, 3.0]),  # RMSE 3
        r("a", "bevpf", 1, [2.0, 2.0]),          # RMSE 2
        r("b", "bevpf", 1, [4.0, 4.0, 4.0, 4.0]),  # RMSE 4
        r("a", "bevpf", 2, [9.0, 9.0]),          # seed 2 lacks route b: left out of the split
        r("a", "dead_reckoning", 0, [30.0, 30.0]),
        r("b", "dead_reckoning", 0, [50.0, 10.0]),
    ]
    stats = {s.method: s for s in aggregate_splits(records)}
    pf = stats["bevpf"]
    assert pf.routes == ("a", "b") and pf.seeds == (0, 1) and pf.poses == 6
    assert pf.metrics["ate_rmse_m"] == MeanStd(mean=2.5, std=pytest.approx(1 / math.sqrt(2)), n=2)  # seeds: 2, 3
    pooled = [math.sqrt((2 * 1 + 4 * 9) / 6), math.sqrt((2 * 4 + 4 * 16) / 6)]
    assert pf.metrics["pooled_rmse_m"].mean == pytest.approx(np.mean(pooled))
    assert pf.metrics["worst_max_m"].mean == pytest.approx(3.5) and pf.worst_route == "b seed 1"
    dr_ate = (30.0 + math.sqrt((2500 + 100) / 2)) / 2
    assert pf.ratio_vs_dead_reckoning == pytest.approx(dr_ate / 2.5)
    assert pf.ratio_vs_retrieval is None
    routes = {(s.route, s.method): s for s in aggregate_routes(records)}
    assert routes[("a", "bevpf")].seeds == (0, 1, 2)
    assert routes[("a", "bevpf")].metrics["ate_rmse_m"].mean == pytest.approx(4.0)
    assert routes[("a", "bevpf")].metrics["ate_rmse_m"].std == pytest.approx(np.std([1, 2, 9], ddof=1))


def test_targets_pass_and_miss_with_their_margins(tmp_path):
    def rec(split, method, seed, e, route=None):
        return _record(route or f"{split}_r", split, method, seed, e, tmp_path)

    records = [
        rec("unseen_test", "bevpf", 0, [1.5, 1.5]),
        rec("unseen_test", "dead_reckoning", 0, [15.0, 15.0]),   # 10× the PF: PASS by 5
        rec("unseen_test", "retrieval", 0, [3.0, 3.0]),          # 2×: MISS by 1
        rec("train", "bevpf", 0, [1.0, 12.0], route="r7"),  # max 12 m: MISS by 2
        rec("train", "dead_reckoning", 0, [4.0, 4.0], route="r7"),
    ]
    checks = {c.name: c for c in evaluate_targets(aggregate_splits(records), records, Targets())}
    ate = checks["unseen_test ATE"]
    assert (ate.verdict, ate.value, ate.margin) == ("PASS", pytest.approx(1.5), pytest.approx(0.5))
    dr = checks["unseen_test vs dead_reckoning"]
    assert (dr.verdict, dr.value, dr.margin, dr.unit) == ("PASS", pytest.approx(10.0), pytest.approx(5.0), "×")
    ret = checks["unseen_test vs retrieval"]
    assert (ret.verdict, ret.value, ret.margin) == ("MISS", pytest.approx(2.0), pytest.approx(-1.0))
    train_rmse = math.sqrt((1 + 144) / 2)
    train_dr = checks["train vs dead_reckoning"]
    assert train_dr.verdict == "MISS" and train_dr.value == pytest.approx(4.0 / train_rmse)
    no_retrieval = checks["train vs retrieval"]
    assert no_retrieval.verdict == "n/a" and "retrieval not evaluated on train" in no_retrieval.detail
    worst = checks["max error"]
    assert (worst.verdict, worst.value, worst.margin) == ("MISS", pytest.approx(12.0), pytest.approx(-2.0))
    assert "r7 seed 0" in worst.detail and "over the bound: r7" in worst.detail
    # A looser bound passes; no unseen routes is "n/a".
    loose = evaluate_targets(aggregate_splits(records), records, Targets(unseen_ate_m=1.0, max_error_m=15.0))
    assert loose[0].verdict == "MISS" and loose[0].margin == pytest.approx(-0.5)
    assert loose[-1].verdict == "PASS"
    train_only = [r for r in records if r.split == "train"]
    assert evaluate_targets(aggregate_splits(train_only), train_only)[0].verdict == "n/a"


@pytest.mark.slow
def test_the_targets_section_of_the_markdown(evaluation):
    result, _ = evaluation
    text = format_splits_markdown(result)
    section = text[text.index("## Targets"):]
    lines = [line for line in section.splitlines() if line.startswith("| **")]
    assert len(lines) == len(result.targets) == 1 + 2 * 3 + 1
    for check, line in zip(result.targets, lines):
        assert line.startswith(f"| **{check.verdict}** | {check.name} |")
        if check.unit == "m":
            assert f"{check.value:.2f} m | {check.margin:+.2f} m" in line
    passed = sum(c.passed is True for c in result.targets)
    assert f"{passed} PASS, {len(result.targets) - passed} MISS" in section
