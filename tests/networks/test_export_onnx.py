"""`bevpf export onnx`: the export wrappers equal `BevPatchNet`, and the ONNX graphs equal PyTorch on onnxruntime.

Real inputs: the first RGB-D frame of Open3D's RGBD test data (isl-org/Open3D, MIT; PrimeSense camera,
depth in millimetres) and a 384² crop of a real drone orthophoto in UTM 50S (cogeotiff/rio-tiler,
BSD-3-Clause), both from `../shared/data/real`.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime
import pytest
import torch

from app.cli import main
from app.commands.export import load_model
from app.paths import config_file
from bevpf_core.config.training import TrainingConfig
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.networks import feature_transform, score_poses, splat_softmax
from bevpf_core.networks.export import (
    DEFAULT_OPSET,
    GRAPH_NAMES,
    MANIFEST_NAME,
    PatchScoringGraph,
    export_onnx,
    graph_specs,
    onnx_graph_modules,
    onnxruntime_parity,
    reference_values,
    splat_softmax_scatter,
)
from bevpf_core.networks.model import seeded_model
from bevpf_core.training.checkpoint import save_training_checkpoint

TOLERANCE = 1e-3  # max |ONNX − PyTorch| asked of every float output (float32 graphs, different kernels)
SCORE_TOLERANCE = 1e-5  # tighter for the scores, which spread over ~0.015 only with random weights
SCORING_INPUTS = ("G", "C_logits", "valid", "F_aerial", "poses_local", "T_local_feat", "res_m_per_px")


@pytest.fixture(scope="module")
def model():
    return seeded_model("lite", seed=0)  # the weights `bevpf export onnx --model lite` exports (seed 0)


@pytest.fixture(scope="module")
def real_inputs(real_data_dir: Path, model, tmp_path_factory) -> dict[str, torch.Tensor]:
    """A real RGB-D frame resized to the ground image, a real aerial crop, and 300 poses around its centre.

    The orthophoto is resampled from 0.35 to 0.15 m/px (the finest map resolution of training's jitter)
    so that the indoor frame's 0.96–2.7 m of depth covers about 150 BEV cells.
    """
    side = model.config.ground_image_px
    rgbd = real_data_dir / "open3d_rgbd"
    bgr = cv2.imread(str(rgbd / "color" / "00000.jpg"), cv2.IMREAD_COLOR)
    depth_mm = cv2.imread(str(rgbd / "depth" / "00000.png"), cv2.IMREAD_UNCHANGED)
    assert bgr.shape == (480, 640, 3) and depth_mm.dtype == np.uint16
    rgb = cv2.resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), (side, side), interpolation=cv2.INTER_AREA)
    depth_m = cv2.resize(depth_mm, (side, side), interpolation=cv2.INTER_NEAREST).astype(np.float32) / 1000.0
    # PrimeSense intrinsics of the 640 × 480 frame, rescaled to side × side (pixel centres at integers).
    sx, sy = side / 640, side / 480
    K = torch.tensor(
        [[525.0 * sx, 0.0, (319.5 + 0.5) * sx - 0.5], [0.0, 525.0 * sy, (239.5 + 0.5) * sy - 0.5], [0.0, 0.0, 1.0]]
    )
    # Camera 1 m above the robot origin, looking ahead, pitched 10° down.
    pitch = math.radians(10.0)
    R_pitch = torch.tensor(
        [[math.cos(pitch), 0.0, math.sin(pitch)], [0.0, 1.0, 0.0], [-math.sin(pitch), 0.0, math.cos(pitch)]]
    )
    T_robot_camera = torch.eye(4)
    T_robot_camera[:3, :3] = R_pitch @ torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T_robot_camera[2, 3] = 1.0
    geomap = GeoMap.open(
        real_data_dir / "rio-tiler" / "pix4d_alpha_nodata_utm50s_0.35m.tif",
        res_m_per_px=0.15,
        cache_dir=tmp_path_factory.mktemp("map_cache"),
    )
    crop = geomap.crop(np.zeros(2), model.config.aerial_crop_px)
    assert crop.valid.all()
    gen = torch.Generator().manual_seed(3)
    poses = torch.cat(
        [20 * torch.rand(300, 2, generator=gen) - 10, 2 * math.pi * torch.rand(300, 1, generator=gen) - math.pi], -1
    )
    return {
        "rgb": torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255.0,
        "depth_m": torch.from_numpy(depth_m)[None],
        "K": K[None],
        "T_robot_camera": T_robot_camera[None],
        "res_m_per_px": torch.tensor([crop.res_m_per_px], dtype=torch.float32),
        "crop_rgb": torch.from_numpy(crop.image.copy()).permute(2, 0, 1)[None].float() / 255.0,
        "poses_local": poses,
        "T_local_feat": feature_transform(torch.from_numpy(crop.T_local_crop)).float(),
    }


@pytest.fixture(scope="module")
def reference(model, real_inputs) -> dict[str, torch.Tensor]:
    """Every graph value computed in PyTorch by the export wrappers."""
    return reference_values(onnx_graph_modules(model), real_inputs)


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[Path, str]:
    """`bevpf export onnx --model lite --out DIR` (the CLI, once per module): the folder and what it printed."""
    out = tmp_path_factory.mktemp("onnx") / "lite"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        rc = main(["export", "onnx", "--model", "lite", "--out", str(out)])
    assert rc == 0, stdout.getvalue()
    return out, stdout.getvalue()


@pytest.fixture(scope="module")
def sessions(exported) -> dict[str, onnxruntime.InferenceSession]:
    out, _ = exported
    return {
        name: onnxruntime.InferenceSession(str(out / f"{name}.onnx"), providers=["CPUExecutionProvider"])
        for name in GRAPH_NAMES
    }


def run_graph(session: onnxruntime.InferenceSession, values: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    feed = {i.name: values[i.name].numpy() for i in session.get_inputs()}
    names = [o.name for o in session.get_outputs()]
    return dict(zip(names, session.run(names, feed)))


# ------------------------------------------------------------------------------------ wrappers = PyTorch


@pytest.mark.slow
def test_graph_modules_compute_bevpatchnet(model, real_inputs, reference):
    """Chained, the graph modules give `encode_ground`, `encode_aerial` and `score` of the real frame."""
    inp = real_inputs
    with torch.no_grad():
        bev = model.encode_ground(inp["rgb"], inp["depth_m"], inp["K"], inp["T_robot_camera"], inp["res_m_per_px"])
        F_aerial = model.encode_aerial(inp["crop_rgb"])
        scores = model.score(bev, F_aerial, inp["poses_local"], inp["T_local_feat"])
    assert int(bev.valid.sum()) >= 100  # the real frame fills part of the grid
    assert torch.equal(reference["valid"], bev.valid)
    expected = {"G": bev.G, "C_logits": bev.C_logits, "log_sigma2": bev.log_sigma2, "F_aerial": F_aerial}
    for name, want in expected.items():
        torch.testing.assert_close(reference[name], want, rtol=0, atol=1e-6, msg=name)
    assert scores.shape == reference["scores"].shape == (300,)
    # Random weights give nearly uniform features: the scores spread over ~0.015 only, but they do differ.
    assert scores.max() - scores.min() > 5e-3
    torch.testing.assert_close(reference["scores"], scores, rtol=0, atol=1e-6)


def test_scatter_splat_equals_splat_softmax():
    """Many points per cell (duplicate indices), dropped points, a batch of two, logits far apart."""
    gen = torch.Generator().manual_seed(4)
    values = torch.randn(2, 500, 6, generator=gen)
    logits = 30 * torch.randn(2, 500, generator=gen)
    cell = torch.randint(-1, 40, (2, 500), generator=gen)
    want = splat_softmax(values, logits, cell, 50)
    got = splat_softmax_scatter(values, logits, cell, 50)
    torch.testing.assert_close(got[0], want[0], rtol=0, atol=1e-6)
    assert torch.equal(got[1], want[1]) and not bool(want[1][:, 40:].any()) and bool(want[1][:, :40].all())


def test_bev_mapper_graph_equals_bev_mapper(model, real_inputs, reference):
    inp = real_inputs
    with torch.no_grad():
        bev, valid = model.bev_mapper(
            reference["features"], inp["depth_m"], inp["K"], inp["T_robot_camera"], inp["res_m_per_px"],
            image_hw=inp["rgb"].shape[-2:],
        )  # fmt: skip
    assert torch.equal(reference["valid"], valid)
    torch.testing.assert_close(reference["bev"], bev, rtol=0, atol=1e-6)


@pytest.mark.parametrize("normalization", ["valid_cells", "grid_cells"])
@pytest.mark.parametrize(("valid_fraction", "offset_m"), [(0.7, 0.0), (0.0, 0.0), (0.7, 6000.0)])
def test_patch_scoring_graph_equals_score_poses(scoring_inputs, normalization, valid_fraction, offset_m):
    """The non-chunked NonZero scoring equals the chunked `score_poses`: also for a frame without valid
    cells, and with the crop and poses 6 km from the map origin (float32 composition, float64 reference)."""
    inp = scoring_inputs(50, bev_cells=32, feature_dim=8, feature_px=48, seed=1)
    inp["valid"] = torch.rand(inp["valid"].shape, generator=torch.Generator().manual_seed(2)) < valid_fraction
    shift = torch.tensor([offset_m, -offset_m])
    inp["poses_local"][..., :2] += shift
    inp["T_local_feat"][:, :2, 2] += shift
    want = score_poses(**inp, normalization=normalization, memory_budget_bytes=2**16)[0]  # several chunks
    graph = PatchScoringGraph((32, 32), normalization)
    got = graph(
        inp["G"], inp["C_logits"], inp["valid"], inp["F_aerial"], inp["poses_local"][0], inp["T_local_feat"][0],
        inp["res_m_per_px"],
    )
    assert got.shape == (50,)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    if normalization == "valid_cells" and valid_fraction == 0.0:
        assert torch.equal(got, torch.zeros(50))
    else:
        assert got.abs().max() > 0.01


def test_patch_scoring_graph_rejects_unknown_normalization():
    with pytest.raises(ValueError, match="normalization"):
        PatchScoringGraph((32, 32), "mean")


# ------------------------------------------------------------------------------------ ONNX = PyTorch


@pytest.mark.slow
def test_onnx_graphs_match_pytorch_on_real_data(sessions, reference):
    """Each graph, fed PyTorch's values of its inputs, reproduces PyTorch's outputs within 1e-3."""
    for name in ("ground_encoder", "bev_mapper", "bev_encoder", "aerial_encoder"):
        for output, got in run_graph(sessions[name], reference).items():
            want = reference[output].numpy()
            assert got.shape == want.shape and got.dtype == want.dtype, f"{name}/{output}"
            if want.dtype == np.bool_:
                assert np.array_equal(got, want), f"{name}/{output}: {np.sum(got != want)} cells differ"
            else:
                assert np.abs(got - want).max() <= TOLERANCE, f"{name}/{output}: {np.abs(got - want).max():.2e}"


@pytest.mark.slow
def test_onnx_bev_mapper_is_deterministic_on_several_threads(exported, reference):
    """onnxruntime's threaded ScatterND races on duplicate indices (up to 0.8 off on this frame); the
    graph's ScatterElements must give PyTorch's BEV on every run."""
    out, _ = exported
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = 4
    for _ in range(3):
        path = str(out / "bev_mapper.onnx")
        session = onnxruntime.InferenceSession(path, options, providers=["CPUExecutionProvider"])
        for _ in range(4):
            got = run_graph(session, reference)
            assert np.abs(got["bev"] - reference["bev"].numpy()).max() <= TOLERANCE
            assert np.array_equal(got["valid"], reference["valid"].numpy())


@pytest.mark.slow
@pytest.mark.parametrize("num_particles", [7, 300, 1])
def test_onnx_scoring_has_a_dynamic_particle_axis(sessions, model, reference, num_particles):
    values = {**reference, "poses_local": reference["poses_local"][:num_particles]}
    with torch.no_grad():
        want = onnx_graph_modules(model)["patch_scoring"](*(values[n] for n in SCORING_INPUTS)).numpy()
    got = run_graph(sessions["patch_scoring"], values)["scores"]
    assert got.shape == want.shape == (num_particles,)
    assert np.abs(got - want).max() <= SCORE_TOLERANCE


@pytest.mark.slow
def test_onnx_pipeline_end_to_end(sessions, reference):
    """The five graphs chained on onnxruntime alone give PyTorch's scores of the real frame."""
    values = {k: reference[k] for k in ("rgb", "depth_m", "K", "T_robot_camera", "res_m_per_px", "crop_rgb")}
    values |= {"poses_local": reference["poses_local"], "T_local_feat": reference["T_local_feat"]}
    for name in GRAPH_NAMES:
        values |= {k: torch.from_numpy(v) for k, v in run_graph(sessions[name], values).items()}
    assert np.array_equal(values["valid"].numpy(), reference["valid"].numpy())
    assert values["scores"].shape == (300,)
    assert (values["scores"] - reference["scores"]).abs().max() <= SCORE_TOLERANCE


def test_onnx_files_pass_the_checker(exported):
    out, _ = exported
    for name in GRAPH_NAMES:
        proto = onnx.load(str(out / f"{name}.onnx"))
        onnx.checker.check_model(proto, full_check=True)
        assert max(o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")) == DEFAULT_OPSET
    scoring = onnx.load(str(out / "patch_scoring.onnx"), load_external_data=False)
    poses = next(i for i in scoring.graph.input if i.name == "poses_local")
    scores = next(o for o in scoring.graph.output if o.name == "scores")
    assert poses.type.tensor_type.shape.dim[0].dim_param  # symbolic: the particle count is not fixed
    assert scores.type.tensor_type.shape.dim[0].dim_param


# ------------------------------------------------------------------------------------ files, manifest, CLI


def test_cli_writes_graphs_and_manifest(exported, sessions, model):
    out, printed = exported
    assert sorted(p.name for p in out.iterdir()) == sorted([*(f"{n}.onnx" for n in GRAPH_NAMES), MANIFEST_NAME])
    for name in GRAPH_NAMES:
        assert f"{name}.onnx" in printed
    manifest = json.loads((out / MANIFEST_NAME).read_text(encoding="utf-8"))
    assert manifest["opset"] == DEFAULT_OPSET == 21
    assert manifest["model"]["config"] == model.config.model_dump(mode="json")
    assert manifest["model"]["weights"] == {"kind": "seeded random weights", "seed": 0, "config": "lite"}
    specs = graph_specs(model)
    for name in GRAPH_NAMES:
        entry = manifest["graphs"][name]
        assert entry["file"] == f"{name}.onnx" and entry["export_s"] > 0
        for kind, listed, session_values in (
            ("inputs", entry["inputs"], sessions[name].get_inputs()),
            ("outputs", entry["outputs"], sessions[name].get_outputs()),
        ):
            assert [s["name"] for s in listed] == [v.name for v in session_values], f"{name} {kind}"
            assert [s["name"] for s in listed] == [s.name for s in specs[name][0 if kind == "inputs" else 1]]
            for spec, value in zip(listed, session_values):
                fixed = [d for d in spec["shape"] if isinstance(d, int)]
                assert fixed == [d for d in value.shape if isinstance(d, int)], f"{name}/{spec['name']}"
                assert spec["description"]
    assert manifest["graphs"]["patch_scoring"]["inputs"][4]["shape"] == ["N", 3]
    assert manifest["graphs"]["patch_scoring"]["outputs"][0]["shape"] == ["N"]


@pytest.mark.slow
def test_onnxruntime_parity_reports_every_output(exported, model):
    out, _ = exported
    diffs = onnxruntime_parity(model, out, particle_counts=(5, 40))
    assert set(diffs) == {
        "ground_encoder/features",
        "bev_mapper/bev",
        "bev_mapper/valid",
        "bev_encoder/G",
        "bev_encoder/C_logits",
        "bev_encoder/log_sigma2",
        "aerial_encoder/F_aerial",
        "patch_scoring/scores[N=5]",
        "patch_scoring/scores[N=40]",
    }
    assert max(diffs.values()) <= TOLERANCE


def test_onnxruntime_parity_names_a_missing_export(tmp_path, model):
    with pytest.raises(FileNotFoundError, match=MANIFEST_NAME):
        onnxruntime_parity(model, tmp_path)


def test_export_rejects_an_old_opset(tmp_path, model):
    with pytest.raises(ValueError, match="opset must be ≥ 18"):
        export_onnx(model, tmp_path / "out", opset=17)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--model", "no_such_model"], "no such checkpoint file, and not a registered model"),
        (["--model", "lite", "--opset", "17"], "opset must be ≥ 18"),
    ],
)
def test_cli_reports_bad_arguments(tmp_path, capsys, argv, message):
    assert main(["export", "onnx", *argv, "--out", str(tmp_path / "out")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_cli_names_a_file_that_is_not_a_checkpoint(tmp_path, capsys):
    bogus = tmp_path / "weights.pt"
    bogus.write_bytes(b"not a checkpoint")
    assert main(["export", "onnx", "--model", str(bogus), "--out", str(tmp_path / "out")]) == 2
    assert str(bogus) in capsys.readouterr().err


def test_cli_loads_the_weights_of_a_checkpoint(tmp_path, model):
    """`--model CKPT` exports the checkpoint's weights (via `load_checkpoint`) and records their origin."""
    trained = seeded_model("lite", seed=5)  # other weights than the module's seeded model
    optimizer = torch.optim.SGD(trained.parameters(), lr=0.1)
    ckpt = save_training_checkpoint(
        tmp_path / "last.pt",
        model=trained,
        criterion=torch.nn.Identity(),
        optimizer=optimizer,
        scheduler=torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0),
        scaler=None,
        training_config=TrainingConfig(),
        epoch=2,
        step=40,
        history=[],
        revision="abc123",
    )
    loaded, source = load_model(str(ckpt), seed=0)
    assert source["kind"] == "checkpoint (training)" and source["git_revision"] == "abc123" and source["step"] == 40
    assert not loaded.training
    for (key, got), want in zip(loaded.state_dict().items(), trained.state_dict().values()):
        assert torch.equal(got, want), key
    key = "bev_encoder.head.2.weight"
    assert not torch.equal(loaded.state_dict()[key], model.state_dict()[key])  # not the seed-0 weights


def test_cli_builds_a_model_config_yaml_with_seeded_weights(model):
    loaded, source = load_model(str(config_file("model", "lite")), seed=0)
    assert source == {"kind": "seeded random weights", "seed": 0, "config": str(config_file("model", "lite"))}
    assert loaded.config == model.config and not loaded.training
    for (key, got), want in zip(loaded.state_dict().items(), model.state_dict().values()):
        assert torch.equal(got, want), key


def test_graph_modules_keep_the_model_mode(model):
    assert all(not m.training for m in onnx_graph_modules(model).values())
