"""Checkpoints: save → load gives identical outputs; weights-only exports; sizes; bad files."""

from __future__ import annotations

import re

import pytest
import torch

from bevpf_core.config.training import TrainingConfig
from bevpf_core.networks.model import build_model, lite_config
from bevpf_core.networks.patch_sampler import feature_transform
from bevpf_core.training.checkpoint import (
    CheckpointError,
    export_weights,
    git_revision,
    load_checkpoint,
    read_checkpoint,
    save_training_checkpoint,
)
from bevpf_core.training.losses import BevPatchCriterion
from bevpf_core.training.trainer import build_optimizer, build_scheduler


def _inputs(config, gen):
    S, A = config.ground_image_px, config.aerial_crop_px
    K = torch.tensor([[S / 2, 0.0, S / 2 - 0.5], [0.0, S / 2, S / 2 - 0.5], [0.0, 0.0, 1.0]])[None]
    T = torch.tensor(
        [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.5], [0.0, 0.0, 0.0, 1.0]]
    )[None]
    rgb = torch.rand(1, 3, S, S, generator=gen)
    depth = 2.0 + 10.0 * torch.rand(1, S, S, generator=gen)
    crop = torch.rand(1, 3, A, A, generator=gen)
    half = A * 0.3 / 2
    T_local_crop = torch.tensor([[0.3, 0.0, -half], [0.0, -0.3, half], [0.0, 0.0, 1.0]])[None]
    poses = torch.cat([torch.randn(1, 8, 2, generator=gen), torch.rand(1, 8, 1, generator=gen)], dim=-1)
    return rgb, depth, K, T, crop, feature_transform(T_local_crop, 4), poses


def _outputs(net, inputs):
    rgb, depth, K, T, crop, T_feat, poses = inputs
    with torch.no_grad():
        bev = net.encode_ground(rgb, depth, K, T, 0.3)
        F_aerial = net.encode_aerial(crop)
        return bev.G, bev.C_logits, bev.log_sigma2, F_aerial, net.score(bev, F_aerial, poses, T_feat)


def _save(path, net, config, step=7, epoch=1, history=None):
    criterion = BevPatchCriterion(config.loss)
    optimizer = build_optimizer(net, criterion, config)
    scheduler = build_scheduler(optimizer, config, 100)
    return save_training_checkpoint(
        path, model=net, criterion=criterion, optimizer=optimizer, scheduler=scheduler, scaler=None,
        training_config=config, epoch=epoch, step=step, history=history or [{"epoch": 1, "unseen_test/recall@1": 0.5}],
    )


def test_save_load_gives_identical_outputs(tmp_path, tiny_model, training_config, seeded):
    config = training_config()
    net = build_model(tiny_model).eval()
    path = _save(tmp_path / "last.pt", net, config)
    loaded, info = load_checkpoint(path, "cpu")
    assert not loaded.training
    inputs = _inputs(tiny_model, torch.Generator().manual_seed(0))
    for a, b in zip(_outputs(net, inputs), _outputs(loaded, inputs)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert info.kind == "training" and info.step == 7 and info.epoch == 1
    assert info.model_config == tiny_model
    assert info.training_config == config
    assert info.history == [{"epoch": 1, "unseen_test/recall@1": 0.5}]
    assert info.git_revision == git_revision()
    raw = read_checkpoint(path)
    assert {"optimizer", "scheduler", "criterion", "torch_rng"} <= raw.keys()


def test_weights_export_half_and_full(tmp_path, tiny_model, training_config, seeded):
    net = build_model(tiny_model).eval()
    path = _save(tmp_path / "last.pt", net, training_config())
    full = export_weights(path, tmp_path / "w32.pt", half=False)
    half = export_weights(path, tmp_path / "w16.pt", half=True)
    inputs = _inputs(tiny_model, torch.Generator().manual_seed(1))
    reference = _outputs(net, inputs)
    net32, info32 = load_checkpoint(full)
    for a, b in zip(reference, _outputs(net32, inputs)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    net16, info16 = load_checkpoint(half)
    assert info16.kind == "weights" and info16.weights_dtype == "float16" and info32.weights_dtype == "float32"
    assert all(p.dtype == torch.float32 for p in net16.parameters())  # cast back on load
    scores32, scores16 = reference[-1], _outputs(net16, inputs)[-1]
    torch.testing.assert_close(scores16, scores32, atol=2e-2, rtol=0)
    assert half.stat().st_size < 0.6 * full.stat().st_size
    assert full.stat().st_size < path.stat().st_size  # no optimizer state
    with pytest.raises(CheckpointError, match="cannot be resumed|weights-only"):
        from bevpf_core.training.trainer import train

        train(tiny_model, training_config(), tmp_path / "nowhere", tmp_path / "run", resume=half)


def test_lite_export_fits_the_shipping_budget(tmp_path, seeded):
    net = build_model(lite_config())
    path = _save(tmp_path / "lite.pt", net, TrainingConfig())
    weights = export_weights(path, tmp_path / "lite_weights.pt", half=True)
    size_mb = weights.stat().st_size / 2**20
    assert size_mb <= 50.0
    assert export_weights(path, tmp_path / "lite32.pt", half=False).stat().st_size / 2**20 <= 50.0


def test_bad_checkpoints_name_the_file(tmp_path):
    missing = tmp_path / "missing.pt"
    with pytest.raises(CheckpointError, match="missing.pt: checkpoint not found"):
        load_checkpoint(missing)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt: not a readable"):
        load_checkpoint(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(CheckpointError, match="other.pt: not a bevpf checkpoint"):
        load_checkpoint(other)


def test_load_rejects_weights_of_another_architecture(tmp_path, tiny_model, training_config, seeded):
    net = build_model(tiny_model)
    path = _save(tmp_path / "a.pt", net, training_config())
    data = torch.load(path, weights_only=True)
    data["model_config"]["feature_dim"] = 12
    torch.save(data, tmp_path / "b.pt")
    with pytest.raises(CheckpointError, match="b.pt: weights do not fit"):
        load_checkpoint(tmp_path / "b.pt")


def test_git_revision_is_a_hash_or_unknown(tmp_path):
    rev = git_revision()
    assert rev == "unknown" or re.fullmatch(r"[0-9a-f]{40}", rev)
    assert git_revision(tmp_path) == "unknown"  # not a repository
