"""The CUDA paths against the CPU: the network's forward pass and scores (random and shipped weights),
a checkpoint loaded onto the GPU, and training steps in float32 and in mixed precision.

Every test here is a `cuda` test: skipped, with the reason, where no CUDA device is available
(tests/conftest.py).
"""

from __future__ import annotations

import copy

import pytest
import torch

from app.models import DEMO_MODEL
from bevpf_core.config import ModelConfig, TrainingConfig
from bevpf_core.networks import BevOutput, BevPatchNet, feature_transform, lite_config
from bevpf_core.networks.model import seeded_model
from bevpf_core.training.checkpoint import load_checkpoint
from bevpf_core.training.losses import BevPatchCriterion
from bevpf_core.training.samples import SampleBatch
from bevpf_core.training.trainer import amp_settings, build_optimizer, forward_loss, train_step

pytestmark = pytest.mark.cuda

CPU, CUDA = torch.device("cpu"), torch.device("cuda")
RES = 0.3
#: CUDA and the CPU round float32 differently (summation order, fused multiply-adds): outputs agree
#: to this relative and absolute tolerance, about 100× the float32 epsilon through the network.
TOL = dict(rtol=1e-4, atol=1e-4)


@pytest.fixture(autouse=True)
def ieee_float32():
    """Full float32 precision on CUDA (no TF32 in convolutions and matmuls) while a test runs."""
    saved = torch.backends.cudnn.conv.fp32_precision, torch.backends.cuda.matmul.fp32_precision
    torch.backends.cudnn.conv.fp32_precision = torch.backends.cuda.matmul.fp32_precision = "ieee"
    yield
    torch.backends.cudnn.conv.fp32_precision, torch.backends.cuda.matmul.fp32_precision = saved


def grid_aligned_frames(config: ModelConfig, batch: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    """B random RGB images and aerial crops, with a camera and depth that lift every point onto a BEV
    cell centre.

    A point's cell is its coordinates rounded, so a point half a cell from every cell border stays
    in its cell whatever the device's float32 rounding: the BEV's valid cells are the same on both
    devices, and every other difference is rounding. The camera is level at 1.5 m; feature pixel
    (i, j) lifts to x = (i + 1)·res ahead, y = (W_f / 2 − j)·(i + 1)·res to the left: with fx = fy =
    s image pixels per feature pixel and the principal point on a lifted pixel, (u − cx) / fx is
    the integer j − W_f / 2.
    """
    side = config.ground_image_px
    lifted = side // config.ground_feature_stride * config.lift_upsample  # feature pixels per side
    s = side // lifted
    centre = s // 2 + s * (lifted // 2)  # the depth pixel nearest feature pixel k's centre is s·k + s//2
    K = torch.tensor([[s, 0.0, centre], [0.0, s, centre], [0.0, 0.0, 1.0]])
    T = torch.tensor([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.5], [0.0, 0.0, 0.0, 1.0]])
    depth = (torch.arange(side) // s + 1).float()[:, None].expand(side, side) * RES  # row i: (i + 1)·res
    crop = config.aerial_crop_px
    half = crop * RES / 2
    T_local_crop = torch.tensor([[RES, 0.0, -half], [0.0, -RES, half], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return dict(
        rgb=torch.rand(batch, 3, side, side, generator=gen),
        depth_m=depth.expand(batch, side, side).clone(),
        K=K.expand(batch, 3, 3).clone(),
        T_robot_camera=T.expand(batch, 4, 4).clone(),
        crop=torch.rand(batch, 3, crop, crop, generator=gen),
        T_local_crop=T_local_crop.expand(batch, 3, 3).clone(),
    )


def _outputs(
    net: BevPatchNet, frames: dict[str, torch.Tensor], poses: torch.Tensor
) -> tuple[BevOutput, torch.Tensor, torch.Tensor]:
    """The BEV, the aerial features and the scores of `poses` (B, N, 3), on the network's device."""
    device = next(net.parameters()).device
    f = {k: v.to(device) for k, v in frames.items()}
    with torch.inference_mode():
        bev = net.encode_ground(f["rgb"], f["depth_m"], f["K"], f["T_robot_camera"], RES)
        F = net.encode_aerial(f["crop"])
        scores = net.score(bev, F, poses.to(device), feature_transform(f["T_local_crop"], 4))
    return bev, F, scores


def _assert_devices_agree(net_cpu: BevPatchNet, net_cuda: BevPatchNet, batch: int = 2, particles: int = 256) -> None:
    frames = grid_aligned_frames(net_cpu.config, batch, torch.Generator().manual_seed(0))
    gen = torch.Generator().manual_seed(1)
    xy, yaw = 6 * torch.randn(batch, particles, 2, generator=gen), torch.rand(batch, particles, 1, generator=gen)
    poses = torch.cat([xy, yaw], -1)
    bev_cpu, F_cpu, scores_cpu = _outputs(net_cpu, frames, poses)
    bev_cuda, F_cuda, scores_cuda = _outputs(net_cuda, frames, poses)
    assert bev_cpu.valid.sum() > 0.02 * bev_cpu.valid.numel()
    assert torch.equal(bev_cuda.valid.cpu(), bev_cpu.valid)
    for name in ("G", "C_logits", "log_sigma2"):
        torch.testing.assert_close(getattr(bev_cuda, name).cpu(), getattr(bev_cpu, name), **TOL, msg=name)
    torch.testing.assert_close(F_cuda.cpu(), F_cpu, **TOL)
    torch.testing.assert_close(scores_cuda.cpu(), scores_cpu, **TOL)


@pytest.mark.parametrize("name", ["tiny", "lite"])
def test_forward_and_scores_on_cuda_match_the_cpu(name, tiny_model_config):
    config = tiny_model_config() if name == "tiny" else lite_config()
    net = seeded_model(config, seed=0)
    _assert_devices_agree(net, copy.deepcopy(net).to(CUDA))


def test_the_shipped_model_loads_onto_cuda_and_matches_the_cpu():
    net_cuda, _ = load_checkpoint(DEMO_MODEL, "cuda")
    assert {t.device.type for t in [*net_cuda.parameters(), *net_cuda.buffers()]} == {"cuda"}
    _assert_devices_agree(load_checkpoint(DEMO_MODEL, "cpu")[0], net_cuda)


def _training_config() -> TrainingConfig:
    """Settings for the tiny network's 128-px crop (15 negatives within 30 m)."""
    return TrainingConfig.model_validate(
        dict(batch_size=2, lr=1e-3, warmup_steps=0, backbone_lr_scale=1.0,
             negatives=dict(count=15, crop_margin_px=8, max_dist_m=30.0))
    )


def _to_uint8(image: torch.Tensor) -> torch.Tensor:
    return (255 * image).round().to(torch.uint8)


def _sample_batch(config: ModelConfig, negatives: int, gen: torch.Generator) -> SampleBatch:
    """Two samples (grid-aligned frames) with a positive each and `negatives` poses around it."""
    frames = grid_aligned_frames(config, 2, gen)
    positives = torch.tensor([[-6.0, -4.0, 0.3], [5.0, 6.0, -1.2]])
    xy, yaw = 8 * torch.rand(2, negatives, 2, generator=gen) - 4, torch.rand(2, negatives, 1, generator=gen) - 0.5
    offsets = torch.cat([xy, yaw], -1)
    return SampleBatch(
        rgb=_to_uint8(frames["rgb"]),
        depth_m=frames["depth_m"],
        K=frames["K"],
        T_robot_camera=frames["T_robot_camera"],
        crop_rgb=_to_uint8(frames["crop"]),
        T_local_crop=frames["T_local_crop"],
        res_m_per_px=torch.full((2,), RES),
        poses_local=torch.cat([positives[:, None], positives[:, None] + offsets], dim=1),
        map_index=torch.zeros(2, dtype=torch.int64),
        route_index=torch.zeros(2, dtype=torch.int64),
        frame_index=torch.arange(2),
    )


def _loss_and_gradients(net, criterion, batch, config, device):
    """The loss terms and every parameter's gradient (float32, no autocast) on `device`, as CPU tensors."""
    net, criterion = net.to(device).train(), criterion.to(device)
    terms, _ = forward_loss(net, criterion, batch.to(device), config=config, amp=amp_settings("off", device))
    terms.loss.backward()
    params = [*net.named_parameters(), *criterion.named_parameters()]
    grads = {name: p.grad.cpu() for name, p in params if p.grad is not None}
    return terms, grads


def test_a_training_step_on_cuda_matches_the_cpu(tiny_model_config):
    config = _training_config()
    net, criterion = seeded_model(tiny_model_config(), seed=0), BevPatchCriterion(config.loss)
    batch = _sample_batch(net.config, config.negatives.count, torch.Generator().manual_seed(2))
    terms_cpu, grads_cpu = _loss_and_gradients(copy.deepcopy(net), copy.deepcopy(criterion), batch, config, CPU)
    terms_cuda, grads_cuda = _loss_and_gradients(copy.deepcopy(net), copy.deepcopy(criterion), batch, config, CUDA)
    assert terms_cuda.cross_negatives == terms_cpu.cross_negatives == 2
    for name in ("loss", "match", "distinct"):
        torch.testing.assert_close(getattr(terms_cuda, name).cpu(), getattr(terms_cpu, name), **TOL, msg=name)
    torch.testing.assert_close(terms_cuda.scores.cpu(), terms_cpu.scores, **TOL)
    assert grads_cuda.keys() == grads_cpu.keys() and len(grads_cpu) > 10
    for name, g in grads_cpu.items():
        error = float((grads_cuda[name] - g).norm())
        assert error <= 1e-3 * float(g.norm()) + 1e-7, f"{name}: |Δ grad| {error:.3g} of |grad| {float(g.norm()):.3g}"


@pytest.mark.parametrize("amp_mode", ["off", "bf16", "fp16"])
def test_training_steps_on_cuda_lower_the_loss(amp_mode, tiny_model_config):
    """Twenty optimiser steps on one batch, in float32 or under autocast (fp16 with a gradient scaler)."""
    config = _training_config()
    if amp_mode == "bf16" and not torch.cuda.is_bf16_supported():
        pytest.skip("this GPU has no bfloat16")
    amp = amp_settings(amp_mode, CUDA)
    net = seeded_model(tiny_model_config(), seed=0).to(CUDA).train()
    criterion = BevPatchCriterion(config.loss).to(CUDA)
    optimizer = build_optimizer(net, criterion, config)
    scaler = torch.amp.GradScaler("cuda") if amp.scaler else None
    batch = _sample_batch(net.config, config.negatives.count, torch.Generator().manual_seed(2)).to(CUDA)
    losses = []
    for _ in range(20):
        terms, log_sigma2 = train_step(net, criterion, optimizer, batch, config=config, amp=amp, scaler=scaler)
        assert torch.isfinite(log_sigma2).all()
        losses.append(float(terms.loss.detach()))  # train_step raises on a non-finite loss
    assert losses[-1] < losses[0], losses
