"""The training loop: a fixed batch is overfit, a run writes its files and metrics, resume continues
at the right step with the same result, schedules and precision settings."""

from __future__ import annotations

import csv
import json
import math

import pytest
import torch
import yaml

from bevpf_core.networks.model import build_model
from bevpf_core.training.checkpoint import load_checkpoint, read_checkpoint
from bevpf_core.training.losses import BevPatchCriterion
from bevpf_core.training.samples import PoseSampleDataset, TrainingData, collate_samples
from bevpf_core.training.trainer import (
    amp_settings,
    build_optimizer,
    build_scheduler,
    forward_loss,
    resolve_device,
    train,
    train_step,
)


@pytest.mark.slow
def test_twenty_steps_overfit_two_samples(small_world, tiny_model, training_config, seeded):
    config = training_config()
    world = TrainingData.open(small_world)
    items = world.frames("train")
    dataset = PoseSampleDataset(world, [items[0], items[40]], model=tiny_model, config=config, augment=False, seed=0)
    batch = collate_samples([dataset[0], dataset[1]])
    net = build_model(tiny_model).train()
    criterion = BevPatchCriterion(config.loss)
    optimizer = build_optimizer(net, criterion, config)
    amp = amp_settings("off", torch.device("cpu"))
    nce = []
    for _ in range(20):
        terms, _ = train_step(net, criterion, optimizer, batch, config=config, amp=amp)
        nce.append(float(terms.nce.mean()))
    assert terms.cross_negatives == 2  # the two frames are far apart: each is the other's negative
    assert nce[0] > 2.0  # about log(1 + 15 + 1) at random weights
    assert nce[-1] < 0.25 * nce[0]
    net.eval()
    with torch.no_grad():
        final, _ = forward_loss(net, criterion, batch, config=config, amp=amp)
    assert (final.scores[:, 0:1] > final.scores[:, 1:]).all()  # both positives now rank first
    world.close()


def test_scheduler_warms_up_then_decays(tiny_model, training_config, seeded):
    config = training_config(lr=1e-3, warmup_steps=4, schedule="cosine")
    net = build_model(tiny_model)
    criterion = BevPatchCriterion(config.loss)
    optimizer = build_optimizer(net, criterion, config)
    groups = {g["name"]: g for g in optimizer.param_groups}
    assert set(groups) == {"network", "backbone", "temperature"}
    assert groups["temperature"]["weight_decay"] == 0.0
    scheduler = build_scheduler(optimizer, config, total_steps=14)
    lrs = []
    for _ in range(14):
        lrs.append(groups["network"]["lr"])
        optimizer.step()
        scheduler.step()
    assert lrs[:4] == pytest.approx([2.5e-4, 5e-4, 7.5e-4, 1e-3])
    assert lrs[4] == pytest.approx(1e-3)
    assert lrs[9] == pytest.approx(0.5e-3 * (1 + math.cos(math.pi * 5 / 10)))
    assert all(a >= b for a, b in zip(lrs[4:], lrs[5:]))


def test_precision_and_device_settings():
    cpu = torch.device("cpu")
    assert not amp_settings("auto", cpu).enabled
    assert amp_settings("bf16", cpu).dtype == torch.bfloat16
    with pytest.raises(ValueError, match="CUDA"):
        amp_settings("fp16", cpu)
    assert resolve_device("cpu") == cpu
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            resolve_device("cuda")


def _read_steps(path):
    with path.open() as fh:
        return list(csv.DictReader(fh))


@pytest.mark.slow
def test_train_writes_a_run_and_resume_continues_at_the_right_step(small_world, tiny_model, training_config, tmp_path):
    config = training_config(epochs=2, max_steps_per_epoch=2, checkpoint_every_steps=1,
                             validation=dict(max_frames_per_split=4, batch_size=4, best_metric="unseen_test/z_sep"))
    straight = train(tiny_model, config, small_world, tmp_path / "straight", progress=False)
    assert straight.steps == 4
    for name in ("config.yaml", "last.pt", "best.pt", "weights.pt", "history.jsonl", "steps.csv"):
        assert (tmp_path / "straight" / name).is_file(), name
    resolved = yaml.safe_load((tmp_path / "straight" / "config.yaml").read_text())
    assert resolved["training"]["epochs"] == 2 and resolved["model"]["name"] == "tiny"
    history = [json.loads(line) for line in (tmp_path / "straight" / "history.jsonl").read_text().splitlines()]
    assert [h["epoch"] for h in history] == [1, 2]
    best_epoch = read_checkpoint(straight.best_checkpoint)["epoch"]
    assert history[best_epoch - 1]["unseen_test/z_sep"] == max(h["unseen_test/z_sep"] for h in history)
    assert json.dumps(history) == json.dumps(straight.history)  # (NaN-safe comparison)
    for split in ("seen_test", "unseen_test"):
        entry = history[-1]
        assert entry[f"{split}/count"] == 4
        assert 0.0 <= entry[f"{split}/recall@1"] <= entry[f"{split}/recall@5"] <= entry[f"{split}/recall@10"] <= 1.0
        assert math.isfinite(entry[f"{split}/z_sep"])
    assert [int(r["step"]) for r in _read_steps(tmp_path / "straight" / "steps.csv")] == [1, 2, 3, 4]

    # The same run in two parts, split at the epoch boundary (same config, so the same schedule).
    first = train(tiny_model, config, small_world, tmp_path / "parts", progress=False, stop_after_steps=2)
    assert first.steps == 2 and [h["epoch"] for h in first.history] == [1]
    resumed = train(tiny_model, config, small_world, tmp_path / "parts", resume=tmp_path / "parts" / "last.pt",
                    progress=False)
    assert resumed.steps == 4
    assert [h["epoch"] for h in resumed.history] == [1, 2]
    assert [int(r["step"]) for r in _read_steps(tmp_path / "parts" / "steps.csv")] == [1, 2, 3, 4]
    a = read_checkpoint(straight.last_checkpoint)
    b = read_checkpoint(resumed.last_checkpoint)
    assert a["step"] == b["step"] == 4
    for key, value in a["model"].items():
        torch.testing.assert_close(b["model"][key], value, rtol=1e-4, atol=1e-6, msg=key)
    for split in ("seen_test", "unseen_test"):
        assert resumed.history[-1][f"{split}/recall@1"] == pytest.approx(straight.history[-1][f"{split}/recall@1"])

    # Mid-epoch: stop after step 3 (inside epoch 2), then resume: the same weights again.
    stopped = train(tiny_model, config, small_world, tmp_path / "mid", progress=False, stop_after_steps=3)
    assert stopped.steps == 3 and [h["epoch"] for h in stopped.history] == [1]
    assert read_checkpoint(stopped.last_checkpoint)["step"] == 3
    finished = train(tiny_model, config, small_world, tmp_path / "mid", resume=stopped.last_checkpoint, progress=False)
    assert finished.steps == 4 and [h["epoch"] for h in finished.history] == [1, 2]
    c = read_checkpoint(finished.last_checkpoint)
    for key, value in a["model"].items():
        torch.testing.assert_close(c["model"][key], value, rtol=1e-4, atol=1e-6, msg=key)


def test_resume_with_another_model_is_refused(small_world, tiny_model, training_config, tmp_path):
    config = training_config(max_steps_per_epoch=1, validation=dict(splits=[]))
    run = train(tiny_model, config, small_world, tmp_path / "run", progress=False)
    other = tiny_model.model_copy(update={"feature_dim": 12})
    with pytest.raises(ValueError, match="model config"):
        train(other, config, small_world, tmp_path / "run2", resume=run.last_checkpoint, progress=False)
    assert run.best_checkpoint is None  # no validation split: nothing to select the best by
    net, info = load_checkpoint(run.weights)
    assert info.kind == "weights" and info.step == 1
    assert net.config.feature_dim == tiny_model.feature_dim


@pytest.mark.slow
def test_fine_tuning_starts_from_the_weights_and_temperature_with_a_fresh_optimiser(
    small_world, tiny_model, training_config, tmp_path
):
    config = training_config(max_steps_per_epoch=2, validation=dict(splits=[]))
    base = train(tiny_model, config, small_world, tmp_path / "base", progress=False)
    stored = read_checkpoint(base.weights)
    tau = stored["inference"]["filter"]["tau_s"]
    assert tau == pytest.approx(base.history[-1]["temperature"], abs=1e-4)  # the learned temperature travels
    assert load_checkpoint(base.weights)[1].inference == {"filter": {"tau_s": tau}}

    # At a vanishing learning rate a fine-tune changes nothing: it starts from the checkpoint's weights.
    frozen = training_config(max_steps_per_epoch=1, lr=1e-12, warmup_steps=0, validation=dict(splits=[]))
    tuned = train(tiny_model, frozen, small_world, tmp_path / "tuned", init_from=base.weights, progress=False)
    after = read_checkpoint(tuned.last_checkpoint)
    assert after["step"] == 1 and [h["epoch"] for h in after["history"]] == [1]  # its own counters
    assert after["optimizer"]["state"] and all(int(s["step"]) == 1 for s in after["optimizer"]["state"].values())
    for key, value in stored["model"].items():
        torch.testing.assert_close(after["model"][key], value.float(), rtol=0, atol=1e-3, msg=key)  # fp16 export
    assert after["inference"]["filter"]["tau_s"] == pytest.approx(tau, abs=1e-4)

    with pytest.raises(ValueError, match="give one"):
        train(tiny_model, frozen, small_world, tmp_path / "x", init_from=base.weights, resume=base.last_checkpoint)
    other = tiny_model.model_copy(update={"feature_dim": 12})
    with pytest.raises(ValueError, match="architecture"):
        train(other, frozen, small_world, tmp_path / "y", init_from=base.weights, progress=False)


@pytest.mark.slow
def test_throughput_is_measured_for_the_loader_and_the_model_step(small_world, tiny_model, training_config):
    from bevpf_core.training.trainer import measure_throughput

    config = training_config(num_workers=0)
    t = measure_throughput(tiny_model, config, small_world, batches=2)
    assert t.batches == 2 and t.batch_size == config.batch_size
    for rate in (t.loader_samples_per_s, t.model_samples_per_s, t.step_samples_per_s):
        assert math.isfinite(rate) and rate > 0
    # A whole step does both jobs: it is slower than either alone (timings are of real work, not
    # asserted against a clock: only their order, which a loaded machine cannot invert by 2×).
    assert t.step_samples_per_s < 2 * min(t.loader_samples_per_s, t.model_samples_per_s)
    assert t.starved == (t.loader_samples_per_s < t.model_samples_per_s)
    with pytest.raises(ValueError, match="fewer than 10001 batches"):
        measure_throughput(tiny_model, config, small_world, batches=10_000)
