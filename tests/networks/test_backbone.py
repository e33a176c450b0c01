"""The timm backbone wrapper: levels, freezing, and loading local safetensors weights."""

from __future__ import annotations

import pytest
import timm
import torch
from safetensors.torch import save_file

from bevpf_core.networks.backbone import Backbone, PretrainedWeightsError

ARCH = "convnext_atto"  # the ConvNeXt family of the paper's backbone, small enough for fast tests


def test_levels_have_the_requested_strides_and_channels(seeded):
    backbone = Backbone(ARCH, reductions=(4, 8, 16, 32), frozen=False)
    feats = backbone(torch.rand(2, 3, 64, 96))
    assert backbone.reductions == (4, 8, 16, 32)
    assert [tuple(f.shape) for f in feats] == [
        (2, c, 64 // r, 96 // r) for c, r in zip(backbone.channels, backbone.reductions)
    ]
    assert backbone.channels == (40, 80, 160, 320)


def test_unknown_stride_is_a_clear_error():
    with pytest.raises(ValueError, match=r"convnext_atto.*strides \[4, 8, 16, 32\].*\[2\]"):
        Backbone(ARCH, reductions=(2, 4))


def test_frozen_backbone_gets_no_gradients_and_stays_in_eval(seeded):
    backbone = Backbone("resnet18", reductions=(4, 8), frozen=True)  # has BatchNorm: eval mode matters
    head = torch.nn.Conv2d(backbone.channels[-1], 1, 1)
    backbone.train()
    assert not backbone.model.training
    loss = head(backbone(torch.rand(2, 3, 32, 32))[-1]).square().mean()
    loss.backward()
    assert all(not p.requires_grad and p.grad is None for p in backbone.parameters())
    assert head.weight.grad is not None and head.weight.grad.abs().sum() > 0


def test_trainable_backbone_gets_gradients(seeded):
    backbone = Backbone(ARCH, reductions=(4, 8), frozen=False)
    backbone(torch.rand(1, 3, 32, 32))[-1].square().mean().backward()
    assert all(p.grad is not None for p in backbone.parameters())


@pytest.mark.parametrize("num_classes", [1000, 0], ids=["with-classifier", "headless-like-dinov3"])
def test_timm_checkpoint_round_trip(tmp_path, seeded, num_classes):
    """A checkpoint with timm's own parameter names (as published) loads into the features wrapper,
    with or without the classifier the wrapper drops (DINOv3 checkpoints have none)."""
    reference = timm.create_model(ARCH, pretrained=False, num_classes=num_classes)
    path = tmp_path / "model.safetensors"
    save_file(reference.state_dict(), path)
    fresh = Backbone(ARCH, reductions=(4, 8, 16))
    loaded = Backbone(ARCH, reductions=(4, 8, 16), weights_path=path)
    expected = reference.state_dict()
    state = loaded.model.state_dict()
    for name, value in state.items():
        source = name if name in expected else name.replace("_", ".", 1)  # stem_0.weight ↔ stem.0.weight
        torch.testing.assert_close(value, expected[source], rtol=0, atol=0, msg=name)
    weight = "stages_0.blocks.0.conv_dw.weight"
    assert not torch.equal(fresh.model.state_dict()[weight], state[weight])  # the load did something


def test_features_wrapper_checkpoint_round_trip(tmp_path, seeded):
    source = Backbone(ARCH, reductions=(4, 8, 16, 32))
    path = tmp_path / "features.safetensors"
    save_file(source.model.state_dict(), path)
    loaded = Backbone(ARCH, reductions=(4, 8, 16, 32), weights_path=path)
    x = torch.rand(1, 3, 64, 64)
    for a, b in zip(source(x), loaded(x)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_missing_file_names_the_file(tmp_path):
    path = tmp_path / "nope.safetensors"
    with pytest.raises(PretrainedWeightsError, match=rf"{path}: backbone weights file not found"):
        Backbone(ARCH, reductions=(4,), weights_path=path)


def test_unreadable_file_names_the_file(tmp_path):
    path = tmp_path / "broken.safetensors"
    path.write_bytes(b"not a safetensors file")
    with pytest.raises(PretrainedWeightsError, match=rf"{path}: not a readable safetensors file"):
        Backbone(ARCH, reductions=(4,), weights_path=path)


def test_checkpoint_of_another_architecture_lists_missing_and_unexpected_keys(tmp_path, seeded):
    path = tmp_path / "resnet18.safetensors"
    save_file(timm.create_model("resnet18", pretrained=False).state_dict(), path)
    with pytest.raises(PretrainedWeightsError) as err:
        Backbone(ARCH, reductions=(4, 8), weights_path=path)
    message = str(err.value)
    assert str(path) in message and "convnext_atto" in message
    assert "missing keys" in message and "stem_0.weight" in message
    assert "unexpected keys" in message and "conv1.weight" in message


def test_checkpoint_with_other_widths_lists_the_mis_shaped_tensors(tmp_path, seeded):
    path = tmp_path / "femto.safetensors"  # same parameter names as atto, wider channels
    save_file(timm.create_model("convnext_femto", pretrained=False).state_dict(), path)
    with pytest.raises(PretrainedWeightsError, match=rf"{path}: \d+ tensors do not fit timm 'convnext_atto'.*stem_0"):
        Backbone(ARCH, reductions=(4, 8), weights_path=path)
