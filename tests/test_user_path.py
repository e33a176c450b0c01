"""The field roboticist's whole path, end to end through the CLI, on a real orthophoto:

    bevpf world drape (ground views on a real photo)   → bags
    bevpf dataset init (map, source config, bags per split) + one recording as a TartanDrive scene
    bevpf dataset check                                 → every recording usable, PNGs
    bevpf train --init-from CKPT --data dataset.yaml    → a fine-tuned checkpoint
    bevpf eval --manifest dataset.yaml                  → tables over every recording, each read with
                                                          its own source config
    bevpf robustness kidnap --manifest dataset.yaml     → the recovery experiment on it

The photo is a 254 m window of the Blacksburg farm orthophoto (USGS NAIP via
cwru-greener-pastures/greener_pastures_worlds, EPSG:26917); bags are written by the project; the
network is the tests' tiny one so that every step runs in seconds.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch
import yaml

from app import cli
from bevpf_core.config.training import TrainingConfig
from bevpf_core.data.dataset import load_dataset
from bevpf_core.data.world.presets import CameraConfig, OdometryConfig
from bevpf_core.networks.model import build_model
from tests.datasets import crop_geotiff, write_tartandrive_scene

BLACKSBURG = "orthophotos/blacksburg_farm_utm17n_0.85m.tif"
TINY_TRAINING = dict(
    epochs=1, batch_size=2, num_workers=0, warmup_steps=0, lr=1e-4, max_steps_per_epoch=2,
    negatives=dict(count=15, crop_margin_px=8, max_dist_m=30.0), augment=dict(crop_center_jitter_px=16.0),
    validation=dict(max_frames_per_split=4, batch_size=4),
)


@pytest.fixture(scope="module")
def drape(tmp_path_factory, real_data_dir):
    """Three 45 m drives (train, seen_test, unseen_test) draped on the photo window."""
    from bevpf_core.data.drape import drape_world

    root = tmp_path_factory.mktemp("user_path")
    photo = crop_geotiff(real_data_dir / BLACKSBURG, root / "farm.tif", 560, 380, 300)
    drape_world(photo, root / "drape", routes=3, route_length_m=45.0, seed=3, workers=1,
                camera=CameraConfig(width_px=64, height_px=48), odometry=OdometryConfig(drift_frac=(0.0, 0.5)),
                progress=False)
    return root


@pytest.mark.slow
def test_init_check_finetune_eval_on_a_real_photo(drape, tiny_model_config, capsys):
    root = drape
    user = root / "user"
    bags = root / "drape" / "bags"
    manifest = user / "dataset.yaml"
    assert cli.main(["dataset", "init", "--map", str(root / "drape" / "map.tif"), "--source", "default",
                     "--name", "farm", "--train", str(bags / "route_00"), "--unseen-test", str(bags / "route_02"),
                     "--out", str(manifest)]) == 0
    # The seen-test drive, as a TartanDrive 2.0 scene with its own (inline) source config: the user
    # edits the manifest to add it.
    from bevpf_core.data.loginfo import open_log

    log = open_log(bags / "route_01")
    source = write_tartandrive_scene(log, user / "scenes" / "route_01")
    data = yaml.safe_load(manifest.read_text())
    # ... on a second map of the dataset (the same photo, a copy: another orthophoto of the same area).
    (user / "maps").mkdir()
    (user / "maps" / "copy.tif").write_bytes((root / "drape" / "map.tif").read_bytes())
    data["maps"]["copy"] = {"path": "maps/copy.tif"}
    data["recordings"].append({"name": "scene_01", "path": "scenes/route_01", "map": "copy",
                               "split": "seen_test", "source": source})
    manifest.write_text(yaml.safe_dump(data, sort_keys=False))
    dataset = load_dataset(manifest)
    assert [(r.name, r.split) for r in dataset.recordings] == [
        ("route_00", "train"), ("route_02", "unseen_test"), ("scene_01", "seen_test")]
    capsys.readouterr()

    assert cli.main(["dataset", "check", str(manifest), "--out", str(user / "check")]) == 0
    report = capsys.readouterr().out
    assert "3 of 3 recordings usable" in report
    assert (user / "check" / "tracks.png").is_file() and (user / "check" / "contact_sheet.png").is_file()

    # A checkpoint to start from (the tiny network, carrying its filter settings as shipped ones do).
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        net = build_model(tiny_model_config())
    ckpt = root / "tiny.pt"
    torch.save({"format": 1, "kind": "weights", "model_config": net.config.model_dump(mode="json"),
                "inference": {"filter": {"tau_s": 0.08}}, "model": net.state_dict()}, ckpt)
    train_yaml = root / "tiny_train.yaml"
    train_yaml.write_text(yaml.safe_dump(TrainingConfig.model_validate(TINY_TRAINING).model_dump(mode="json")))
    run = root / "finetune"
    assert cli.main(["train", "--init-from", str(ckpt), "--data", str(manifest), "--config", str(train_yaml),
                     "--out", str(run), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "fine-tuning from" in printed and "seen_test/recall@1" in printed and "unseen_test/recall@1" in printed
    resolved = yaml.safe_load((run / "config.yaml").read_text())
    assert resolved["init_from"] == str(ckpt) and resolved["data"] == [str(manifest)]

    ev = root / "eval"
    assert cli.main(["eval", "--manifest", str(manifest), "--model", str(run / "weights.pt"),
                     "--methods", "bevpf,dead_reckoning", "--frames", "0:6", "--set", "filter.num_particles=16",
                     "--threads", "1", "--quiet", "--out", str(ev)]) == 0
    # One trajectory figure per split and map: the scene drove the second map.
    assert {p.name for p in ev.glob("trajectories_*.png")} == {
        "trajectories_train_map.png", "trajectories_unseen_test_map.png", "trajectories_seen_test_copy.png"}
    with (ev / "results.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert {(r["route"], r["split"], r["method"]) for r in rows} == {
        (name, split, method) for name, split in (("route_00", "train"), ("route_02", "unseen_test"),
                                                  ("scene_01", "seen_test"))
        for method in ("bevpf", "dead_reckoning")}
    summary = json.loads((ev / "summary.json").read_text())
    assert summary["dataset"] == "farm"
    # The TartanDrive scene ran on its own source config (its frames came through the scene reader)
    # and on the dataset's map; the learned τ_s travelled with the fine-tuned checkpoint.
    scene_run = json.loads((ev / "runs" / "scene_01" / "bevpf" / "seed0" / "summary.json").read_text())
    assert scene_run["frames"] == 6
    config = yaml.safe_load((ev / "runs" / "scene_01" / "bevpf" / "seed0" / "config.yaml").read_text())
    assert config["source"]["kind"] == "tartandrive_scene" and Path(config["map"]["path"]).name == "copy.tif"
    tau = torch.load(run / "weights.pt", weights_only=True)["inference"]["filter"]["tau_s"]
    assert config["filter"]["tau_s"] == pytest.approx(tau)

    assert cli.main(["robustness", "kidnap", "--manifest", str(manifest), "--model", str(run / "weights.pt"),
                     "--splits", "seen_test,unseen_test", "--kidnaps", "1", "--within", "4", "--jump-m", "10",
                     "--set", "filter.num_particles=16", "--set", "global_init.yaw_bins=8",
                     "--set", "recovery.warmup_frames=2", "--threads", "1", "--no-plot", "--quiet",
                     "--out", str(root / "kidnap")]) == 0
    kidnap = json.loads((root / "kidnap" / "kidnap.json").read_text())
    assert {t["route"] for t in kidnap["trials"]} == {"route_02", "scene_01"}
