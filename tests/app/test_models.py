"""Shipped checkpoints carry their filter settings, and commands pick the right shipped model."""

from __future__ import annotations

import argparse

import pytest
import torch

from app.commands.run import resolve_config, resolve_filter
from app.models import DEMO_MODEL, REAL_MODEL, default_model
from bevpf_core.training.checkpoint import read_checkpoint_info


def _with_inference(src, dst, inference):
    data = torch.load(src, weights_only=True)
    if inference is None:
        data.pop("inference", None)
    else:
        data["inference"] = inference
    torch.save(data, dst)
    return dst


def test_the_shipped_demo_model_carries_its_tau_s():
    assert read_checkpoint_info(DEMO_MODEL).inference == {"filter": {"tau_s": 0.05}}
    assert resolve_filter(None, DEMO_MODEL).tau_s == 0.05


def test_filter_settings_come_from_the_checkpoint_unless_a_filter_is_named(tmp_path):
    ckpt = _with_inference(DEMO_MODEL, tmp_path / "m.pt", {"filter": {"tau_s": 0.031}})
    assert resolve_filter(None, ckpt).tau_s == 0.031
    assert resolve_filter(None, None).tau_s == 1.0  # no checkpoint: the paper's default
    assert resolve_filter("default", ckpt).tau_s == 1.0  # a named config wins over the checkpoint
    old = _with_inference(DEMO_MODEL, tmp_path / "old.pt", None)
    assert resolve_filter(None, old).tau_s == 1.0  # checkpoints from before the entry: the defaults
    bad = _with_inference(DEMO_MODEL, tmp_path / "bad.pt", {"filter": {"tau_s": -1.0}})
    with pytest.raises(ValueError, match="bad.pt: its filter settings"):
        resolve_filter(None, bad)
    # `bevpf run`'s whole resolution: the checkpoint's value under --set overrides.
    args = argparse.Namespace(log=tmp_path, map=DEMO_MODEL, source="default", filter=None, model=ckpt,
                              overrides=["filter.num_particles=64"])
    config = resolve_config(args)
    assert config.filter.tau_s == 0.031 and config.filter.num_particles == 64
    args.overrides = ["filter.tau_s=0.2"]
    assert resolve_config(args).filter.tau_s == 0.2


def test_the_default_model_is_the_demo_one_on_synthetic_worlds_only(tmp_path):
    from bevpf_core.data.dataset import DatasetSpec, MapSpec, RecordingSpec

    (tmp_path / "bag").mkdir()
    (tmp_path / "bag.yaml").write_text("bevpf_sidecar_version: 1\nmetadata:\n  generator: bevpf world generate\n")
    assert default_model(log=tmp_path / "bag") == DEMO_MODEL
    (tmp_path / "real").mkdir()
    assert default_model(log=tmp_path / "real") == REAL_MODEL
    (tmp_path / "map.tif").write_bytes(b"")
    spec = DatasetSpec(name="d", maps={"m": MapSpec(path="map.tif")},
                       recordings=[RecordingSpec(name="r", path="real", map="m", split="train")])
    spec.save(tmp_path / "dataset.yaml")
    assert default_model(dataset=tmp_path) == REAL_MODEL
    (tmp_path / "world.yaml").write_text("generator: bevpf world generate\nname: demo\n")
    spec.model_copy(update={"provenance": "world.yaml"}).save(tmp_path / "dataset.yaml")
    assert default_model(dataset=tmp_path) == DEMO_MODEL
