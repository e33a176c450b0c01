"""Training on several processes: the global batch is split over the ranks without changing it, and two
gloo processes under torchrun resume a run and follow the single-process run step for step, with rank 0
alone writing the run folder. The 20-step comparison on the lite network is docs/training.md's."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from bevpf_core.training.checkpoint import read_checkpoint
from bevpf_core.training.distributed import DistributedContext, GlobalBatchSampler, process_group
from bevpf_core.training.trainer import train

REPO = Path(__file__).resolve().parents[2]

# Per-step losses of two processes against one. The gathered batch, the loss and the averaged gradient
# are those of one process; only the order of float32 sums differs (the encoders' weight gradients are
# summed over 2 shares, then averaged): about 1e-7 of the loss per step (the lite network's 20 steps of
# docs/training.md differ by 9.5e-7 at most), far inside this.
LOSS_TOL = 1e-4


def _rank(r: int, world: int) -> DistributedContext:
    return DistributedContext(rank=r, local_rank=r, world_size=world, local_world_size=world)


def test_the_ranks_shares_of_a_step_are_the_single_process_batch():
    n, batch, world = 23, 4, 2
    single = list(GlobalBatchSampler(n, seed=5, epoch=3, batch_size=batch))
    gen = torch.Generator().manual_seed(5 * 1_000_003 + 3)
    # The single process's order as before; a trailing partial batch is dropped.
    assert single == torch.randperm(n, generator=gen)[: (n // batch) * batch].tolist()
    shares = [list(GlobalBatchSampler(n, 5, 3, batch_size=batch, context=_rank(r, world))) for r in range(world)]
    local = batch // world
    assert all(len(s) == len(single) // world for s in shares)
    for step in range(n // batch):  # rank 0's rows then rank 1's: the global batch in its order
        rows = [i for s in shares for i in s[step * local : (step + 1) * local]]
        assert rows == single[step * batch : (step + 1) * batch]
    resumed = GlobalBatchSampler(n, seed=5, epoch=3, batch_size=batch, start_step=2, context=_rank(1, world))
    assert list(resumed) == shares[1][2 * local :] and len(resumed) == len(shares[1]) - 2 * local


def test_a_batch_the_world_size_does_not_divide_is_refused_before_anything_starts(tiny_model, training_config,
                                                                                 tmp_path):
    three = _rank(0, 3)
    with pytest.raises(ValueError, match=r"batch_size=4 is not divisible by the 3 training processes"):
        train(tiny_model, training_config(batch_size=4), tmp_path / "no_data", tmp_path / "run", distributed=three)
    assert not (tmp_path / "run").exists()


def test_the_context_comes_from_torchrun_s_environment():
    assert DistributedContext.from_environment({}) == DistributedContext()
    assert not DistributedContext.from_environment({"WORLD_SIZE": "1", "RANK": "0", "LOCAL_RANK": "0"}).enabled
    env = {"WORLD_SIZE": "4", "RANK": "3", "LOCAL_RANK": "1", "LOCAL_WORLD_SIZE": "2"}
    context = DistributedContext.from_environment(env)
    assert context == DistributedContext(rank=3, local_rank=1, world_size=4, local_world_size=2)
    assert context.enabled and not context.is_main and context.local_batch_size(8) == 2
    with pytest.raises(ValueError, match="inconsistent"):
        DistributedContext.from_environment(env | {"RANK": "4"})


@pytest.mark.skipif(torch.cuda.device_count() >= 2, reason="needs a machine with fewer than 2 GPUs")
def test_more_local_ranks_than_gpus_is_a_clear_error():
    second = _rank(1, 2)
    with pytest.raises(ValueError, match=r"2 processes on this node but \d CUDA device\(s\)"):
        with process_group(second, "cuda"):
            pass
    with pytest.raises(ValueError, match="give 'cuda'"):
        with process_group(second, "cuda:0"):
            pass


def _torchrun(*args: str) -> subprocess.CompletedProcess:
    """`bevpf train ARGS` on 2 CPU processes (gloo), as docs/training.md launches it."""
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
               "-m", "app.cli", "train", *args, "--device", "cpu", "--quiet"]
    done = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    return done


def _losses(path: Path) -> dict[int, float]:
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    steps = [int(r["step"]) for r in rows]
    assert len(steps) == len(set(steps)), f"steps logged more than once: {steps}"
    return {int(r["step"]): float(r["loss"]) for r in rows}


@pytest.mark.slow
def test_two_processes_resume_a_run_and_follow_the_single_process_run(small_world, tiny_model, training_config,
                                                                      tmp_path):
    config = training_config(batch_size=4, epochs=2, max_steps_per_epoch=2,
                             validation=dict(max_frames_per_split=2, batch_size=2))
    single = train(tiny_model, config, small_world, tmp_path / "single", progress=False)
    # The same run, its first epoch in one process and the rest under torchrun (one launch: most of a
    # launch's time is two processes importing torch).
    out = tmp_path / "two"
    train(tiny_model, config, small_world, out, progress=False, stop_after_steps=2)
    model_yaml, train_yaml = tmp_path / "tiny.yaml", tmp_path / "train.yaml"
    model_yaml.write_text(yaml.safe_dump(tiny_model.model_dump(mode="json")))
    train_yaml.write_text(yaml.safe_dump(config.model_dump(mode="json")))
    resumed = _torchrun("--model", str(model_yaml), "--config", str(train_yaml), "--data", str(small_world),
                        "--out", str(out), "--resume", str(out / "last.pt"))
    assert resumed.stdout.count("trained 4 steps") == 1  # rank 0 alone prints

    # Rank 0 alone wrote the folder: each step and epoch once, no stray temporary files.
    assert sorted(p.name for p in out.iterdir()) == ["config.yaml", "history.jsonl", "last.pt", "steps.csv",
                                                     "weights.pt"]
    assert yaml.safe_load((out / "config.yaml").read_text())["world_size"] == 2
    assert [json.loads(line)["epoch"] for line in (out / "history.jsonl").read_text().splitlines()] == [1, 2]
    one, two = _losses(tmp_path / "single" / "steps.csv"), _losses(out / "steps.csv")
    assert sorted(two) == sorted(one) == [1, 2, 3, 4]
    assert max(abs(two[s] - one[s]) for s in (3, 4)) < LOSS_TOL, (one, two)

    # The checkpoint is the unwrapped network's, at the single process's weights. Adam moves every
    # coordinate by about lr whatever its gradient's size, so where a gradient is float noise the two
    # runs may step apart by up to lr: a tenth of it bounds what rounding does in 2 steps.
    a, b = read_checkpoint(single.last_checkpoint), read_checkpoint(out / "last.pt")
    assert b["step"] == 4 and set(b["model"]) == set(a["model"])
    for key, value in a["model"].items():
        torch.testing.assert_close(b["model"][key], value, rtol=0, atol=0.1 * config.lr, msg=key)
