"""The evaluation across processes and machines: `--workers K` and `--shard I/N` + merge give the
numbers of one process, a failed run is named and the others kept, a merge names what is missing.

A 200 m world with two short routes, the tiny random-weight network, four frames per run: the numbers
are plumbing; what is checked is that they are the same, bit for bit, however the runs were spread.
"""

from __future__ import annotations

import csv
import json
import shutil
from collections import Counter
from pathlib import Path

import pytest
import torch

from bevpf_core.config.schema import BevpfConfig
from bevpf_core.data.dataset import load_dataset
from bevpf_core.localization.eval_report import write_report
from bevpf_core.localization.eval_shards import MergeError, Shard, shard_numbers
from bevpf_core.localization.evaluate import (
    EvalRunError,
    EvalSpec,
    merge_evaluation,
    plan_runs,
    run_evaluation,
    select_routes,
)
from tests.worlds import save_weights_checkpoint, small_world

METHODS = ("bevpf", "dead_reckoning", "gps")
TIMING_COLUMNS = ("wall_s", "ms_per_frame")
"""The report's columns that time the runs rather than measure their errors."""
BOOKKEEPING_KEYS = ("wall_s", "run_wall_s_total", "load_average", "runs")
"""The summary's fields that time the evaluation or count what it found finished."""


@pytest.fixture(scope="module")
def parallel_world(tmp_path_factory):
    """A 200 m world with a 25–30 m train route and an unseen-test route."""
    return small_world(tmp_path_factory.mktemp("eval_parallel") / "world", "eval_parallel_test", num_unseen_test=1,
                       length_m=(25.0, 30.0))


@pytest.fixture(scope="module")
def checkpoint(tiny_model_config, tmp_path_factory):
    from bevpf_core.networks.model import seeded_model

    return save_weights_checkpoint(seeded_model(tiny_model_config()), tmp_path_factory.mktemp("eval_parallel_ckpt") / "tiny.pt")


@pytest.fixture(scope="module")
def config(parallel_world):
    base = BevpfConfig()
    return base.model_copy(update={
        "map": base.map.model_copy(update={"path": parallel_world / "aerial.tif"}),
        "filter": base.filter.model_copy(update={"num_particles": 16}),
    })


def _spec(world, checkpoint, **changes) -> EvalSpec:
    values = dict(manifest_path=world / "dataset.yaml", model_path=checkpoint, methods=METHODS, seeds=2, stop=4)
    values.update(changes)
    return EvalSpec(**values)


@pytest.fixture(scope="module")
def one_process(parallel_world, checkpoint, config, tmp_path_factory):
    """The evaluation in this process on one torch thread, with its report."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        result = run_evaluation(_spec(parallel_world, checkpoint), config, tmp_path_factory.mktemp("one") / "eval",
                                progress=False, plot_runs=False)
    finally:
        torch.set_num_threads(threads)
    write_report(result, plots=False)
    return result


def _csv(path: Path, out: Path) -> list[dict[str, str]]:
    """The rows of a report CSV, wall times left out and run folders relative to the evaluation's."""
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        for column in TIMING_COLUMNS:
            row.pop(column, None)
        if "run_dir" in row:
            row["run_dir"] = str(Path(row["run_dir"]).relative_to(out))
    return rows


def _summary(out: Path) -> dict:
    summary = json.loads((out / "summary.json").read_text())
    return {k: v for k, v in summary.items() if k not in BOOKKEEPING_KEYS}


def _assert_same_evaluation(out: Path, reference: Path) -> None:
    """Every number of the report and every run's trajectory as in `reference`, timings aside."""
    for name in ("results.csv", "table_routes.csv", "table_splits.csv"):
        assert _csv(out / name, out) == _csv(reference / name, reference), name
    assert _summary(out) == _summary(reference)
    trajectories = sorted(p.relative_to(reference) for p in reference.glob("runs/*/*/seed*/trajectory.csv"))
    assert len(trajectories) == 2 * (2 + 1 + 1)
    for path in trajectories:
        assert (out / path).read_bytes() == (reference / path).read_bytes(), path


@pytest.mark.slow
def test_two_workers_give_the_numbers_of_one_process_and_name_a_failed_run(one_process, parallel_world, checkpoint,
                                                                          config, tmp_path):
    out = tmp_path / "eval"
    spec = _spec(parallel_world, checkpoint)
    blocked = out / "runs" / "route_01" / "bevpf" / "seed1"
    blocked.parent.mkdir(parents=True)
    blocked.write_text("a file where the run's folder goes")
    with pytest.raises(EvalRunError) as failed:
        run_evaluation(spec, config, out, progress=False, plot_runs=False, workers=2)
    assert [(run.route.name, run.method, run.seed) for run, _ in failed.value.failures] == [("route_01", "bevpf", 1)]
    assert "1 run(s) failed" in str(failed.value) and "route_01/bevpf seed 1: NotADirectoryError" in str(failed.value)
    assert len(list(out.glob("runs/*/*/seed*/eval_run.json"))) == 7  # the other runs finished
    assert {json.loads(p.read_text())["threads"] for p in out.glob("runs/*/*/seed*/summary.json")} == {1}

    blocked.unlink()  # and the failed run again, here on one thread (a second pool would only cost its start)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        result = run_evaluation(spec, config, out, progress=False, plot_runs=False)
    finally:
        torch.set_num_threads(threads)
    assert result.run_count == {"planned": 8, "ran": 1, "skipped": 7}
    assert [(r.route, r.method, r.seed) for r in result.records] == [
        (r.route, r.method, r.seed) for r in one_process.records]
    write_report(result, plots=False)
    _assert_same_evaluation(out, one_process.out_dir)


@pytest.mark.slow
def test_two_shards_merged_give_the_numbers_of_one_process(one_process, parallel_world, checkpoint, config,
                                                           tmp_path):
    spec = _spec(parallel_world, checkpoint)
    shards = [tmp_path / "shard1", tmp_path / "shard2"]  # one folder each, as on machines without a shared disk
    for index, folder in enumerate(shards, start=1):
        result = run_evaluation(spec, config, folder, progress=False, plot_runs=False, shard=Shard(index, 2))
        assert result.run_count == {"planned": 4, "ran": 4, "skipped": 0}
        assert (folder / "shards" / f"shard-{index}-of-2.json").is_file()
        assert not (folder / "summary.json").exists()

    # A merge with one shard's folder missing names the other's runs and the shard that should make them.
    with pytest.raises(MergeError) as missing:
        merge_evaluation(tmp_path / "incomplete", [shards[0]])
    message = str(missing.value)
    assert "shard(s) 2/2 left no marker" in message and "4 of the 8 planned runs are missing" in message
    names = [f"{d.parent.parent.name}/{d.parent.name} seed {d.name[4:]} (shard 2/2)" for d in shards[1].glob("runs/*/*/seed*")]
    assert len(names) == 4 and all(name in message for name in names), message
    # A shard's folder copied and named twice: its marker, and without it its runs, are found twice.
    copy = tmp_path / "shard2_copy"
    shutil.copytree(shards[1], copy)
    with pytest.raises(MergeError, match="shard 2/2 left a marker in both"):
        merge_evaluation(tmp_path / "twice", [*shards, copy])
    (copy / "shards" / "shard-2-of-2.json").unlink()
    with pytest.raises(MergeError, match=r"4 run\(s\) found more than once"):
        merge_evaluation(tmp_path / "twice", [*shards, copy])

    out = tmp_path / "merged"
    merged = merge_evaluation(out, shards)
    assert merged.run_count == one_process.run_count == {"planned": 8, "ran": 8, "skipped": 0}
    write_report(merged, plots=False)
    _assert_same_evaluation(out, one_process.out_dir)
    # The merged folder is a whole evaluation: it merges again alone, and resumes with every run finished.
    assert merge_evaluation(out).run_count == merged.run_count
    assert run_evaluation(spec, config, out, progress=False, plot_runs=False).run_count["skipped"] == 8


@pytest.mark.slow
def test_a_merge_refuses_shards_of_another_evaluation(parallel_world, checkpoint, config, tmp_path):
    gps = _spec(parallel_world, checkpoint, methods=("gps",))
    run_evaluation(gps, config, tmp_path / "a", progress=False, plot_runs=False, shard=Shard(1, 2))
    run_evaluation(gps, config, tmp_path / "b", progress=False, plot_runs=False, shard=Shard(2, 3))
    with pytest.raises(MergeError, match=r"shard 2/3, .* shard 1/2: the shards of one evaluation have one N"):
        merge_evaluation(tmp_path / "out", [tmp_path / "a", tmp_path / "b"])
    other = config.model_copy(update={"filter": config.filter.model_copy(update={"num_particles": 8})})
    run_evaluation(gps, other, tmp_path / "c", progress=False, plot_runs=False, shard=Shard(2, 2))
    with pytest.raises(MergeError, match=r"shards of different evaluations \(they differ in config\)"):
        merge_evaluation(tmp_path / "out", [tmp_path / "a", tmp_path / "c"])
    with pytest.raises(MergeError, match="no shard markers"):
        merge_evaluation(tmp_path / "out")


@pytest.mark.slow
def test_in_one_process_every_run_is_tried_and_the_failed_ones_run_again(parallel_world, checkpoint, config,
                                                                        tmp_path):
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a checkpoint")
    out = tmp_path / "eval"
    methods = ("bevpf", "dead_reckoning")
    with pytest.raises(EvalRunError) as failed:
        run_evaluation(_spec(parallel_world, broken, seeds=1, methods=methods), config, out, progress=False,
                       plot_runs=False)
    assert [(run.route.name, run.method) for run, _ in failed.value.failures] == [
        ("route_00", "bevpf"), ("route_01", "bevpf")]
    assert "route_00/bevpf seed 0: CheckpointError:" in str(failed.value)
    again = run_evaluation(_spec(parallel_world, checkpoint, seeds=1, methods=methods), config, out, progress=False,
                           plot_runs=False)
    assert again.run_count == {"planned": 4, "ran": 2, "skipped": 2}


def test_the_shards_split_the_plan_and_share_out_each_method(parallel_world, checkpoint, tmp_path):
    dataset = load_dataset(parallel_world)
    spec = _spec(parallel_world, checkpoint, seeds=5)
    plan = plan_runs(spec, dataset, select_routes(dataset, None, None), BevpfConfig(), tmp_path)
    assert len(plan) == 2 * (5 + 2)
    for count in (1, 2, 3, 8):
        parts = [Shard(index, count).select(plan) for index in range(1, count + 1)]
        assert sorted(run.out_dir for part in parts for run in part) == sorted(run.out_dir for run in plan)
        for method in METHODS:  # each shard holds its share of every method, give or take one run
            share = Counter(number for number, run in zip(shard_numbers(plan, count), plan) if run.method == method)
            assert max(share.values()) - min(share.get(i, 0) for i in range(1, count + 1)) <= 1
    # Plan order: seed 0 of each route (bevpf, dead_reckoning, gps), then bevpf alone at seeds 1 … 4.
    # bevpf's ten runs are dealt 1, 2, 3, 1, …, then dead reckoning's two from 2 on, then GPS's from 1.
    assert shard_numbers(plan, 3) == [1, 2, 1, 2, 3, 2, 3, 1, 2, 3, 1, 2, 3, 1]


@pytest.mark.parametrize("text, message", [
    ("3/2", "--shard 3/2: I must be in 1..N"),
    ("0/4", "--shard 0/4: I must be in 1..N"),
    ("1/0", "--shard 1/0: N must be ≥ 1"),
    ("2", "--shard '2': expected I/N"),
    ("-1/2", "--shard '-1/2': expected I/N"),
])
def test_bad_shards_are_refused(text, message):
    with pytest.raises(ValueError, match=message):
        Shard.parse(text)


def test_a_shard_parses_from_its_slurm_spelling():
    assert Shard.parse("8/8") == Shard(8, 8) and str(Shard.parse(" 3 / 8 ")) == "3/8"
    assert Shard(3, 8).marker_name == "shard-3-of-8.json"
