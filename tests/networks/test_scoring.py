"""Particle scoring: the formula, the two normalisations, the valid-cell gather, chunking, gradients,
working memory and the resident set."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from bevpf_core.localization.bench import peak_memory_mib
from bevpf_core.networks.patch_sampler import feature_transform, sample_patches
from bevpf_core.networks.scoring import CPU_CHUNK_BYTES, chunk_size_for_budget, score_poses, scored_cells

T_LOCAL_CROP = torch.tensor([[0.5, 0.0, -20.0], [0.0, -0.5, 20.0], [0.0, 0.0, 1.0]])  # 80 px crop, 40 m


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Score on one torch thread (restored after each test): on the shared 2-core machines two OpenMP
    threads wait on each other when another process holds a core (the paper-size memory test took
    10 s on two threads under load)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def small_inputs(batch=2, num=37, channels=8, bev=16, feat=20, seed=0):
    gen = torch.Generator().manual_seed(seed)
    poses = torch.cat([6 * torch.randn(batch, num, 2, generator=gen), 7 * torch.rand(batch, num, 1, generator=gen)], -1)
    poses[:, 0, :2] = 100.0  # one particle off the crop
    return dict(
        G=torch.randn(batch, channels, bev, bev, generator=gen),
        C_logits=torch.randn(batch, 1, bev, bev, generator=gen),
        valid=torch.rand(batch, 1, bev, bev, generator=gen) > 0.4,
        F_aerial=torch.randn(batch, channels, feat, feat, generator=gen),
        poses_local=poses,
        T_local_feat=feature_transform(T_LOCAL_CROP)[None].expand(batch, 3, 3),
        res_m_per_px=torch.tensor([0.5, 0.7])[:batch],
    )


def reference_scores(inp, normalization):
    """Eq. 3 written out on all patches at once."""
    patches = sample_patches(
        inp["F_aerial"], inp["poses_local"], inp["T_local_feat"], inp["G"].shape[-2:], inp["res_m_per_px"]
    )
    cos = (F.normalize(patches, dim=2, eps=1e-6) * F.normalize(inp["G"], dim=1, eps=1e-6)[:, None]).sum(
        2
    )  # (B, N, H, W)
    w = torch.sigmoid(inp["C_logits"])  # (B, 1, H, W)
    if normalization == "valid_cells":
        w = w * inp["valid"]
        return (cos * w).sum((2, 3)) / inp["valid"].sum((1, 2, 3))[:, None]
    return (cos * w).sum((2, 3)) / (w.shape[-1] * w.shape[-2])


def per_particle_bytes(inp, normalization):
    """Working bytes of one particle: the scored cells are the valid ones (most of any frame in the
    batch) or all of them."""
    valid = inp["valid"].flatten(1)
    cells = valid.shape[1] if normalization == "grid_cells" else int(valid.sum(1).max())
    return valid.shape[0] * cells * (2 * inp["G"].shape[1] + 8) * 4


@pytest.mark.parametrize("normalization", ["valid_cells", "grid_cells"])
@pytest.mark.parametrize("chunk", [1, 5, 1000], ids=["chunk-1", "chunk-uneven", "one-chunk"])
def test_chunked_scores_equal_the_formula(normalization, chunk, device):
    inp = {key: value.to(device) for key, value in small_inputs().items()}
    budget = chunk * per_particle_bytes(inp, normalization)
    scores = score_poses(**inp, normalization=normalization, memory_budget_bytes=budget)
    assert scores.shape == (2, 37)
    torch.testing.assert_close(scores, reference_scores(inp, normalization))
    assert (scores[:, 0] == 0).all()  # off the crop: zero features, zero cosine
    assert (scores.abs() <= 1).all()


def test_frames_with_different_valid_counts_and_an_empty_frame():
    inp = small_inputs()
    inp["valid"][1] = False  # frame 1: nothing lifted
    inp["valid"][0, 0, :3] = False
    scores = score_poses(**inp)
    torch.testing.assert_close(scores[0], reference_scores(inp, "valid_cells")[0])
    assert (scores[1] == 0).all()


def test_valid_cell_gather_matches_the_full_grid_path_at_the_lite_shape():
    """Sampling only the valid cells (a tenth of a 64² grid, D = 16, a 48² feature map) gives the scores
    of sampling every cell and masking: a frame with valid cells, one without any, and particles
    wholly off the crop (score exactly 0)."""
    inp = small_inputs(batch=3, num=100, channels=16, bev=64, feat=48, seed=7)
    inp["res_m_per_px"] = torch.tensor([0.3, 0.45, 0.3])
    gen = torch.Generator().manual_seed(8)
    inp["valid"] = torch.rand(3, 1, 64, 64, generator=gen) < 0.1
    inp["valid"][2] = False  # nothing lifted in frame 2
    off_crop = [[300.0, 0.0], [-300.0, 10.0], [0.0, 300.0], [5.0, -300.0], [200.0, 200.0]]
    inp["poses_local"][:, :5, :2] = torch.tensor(off_crop)
    with torch.no_grad():
        scores = score_poses(**inp)
        reference = reference_scores(inp, "valid_cells")
    reference[2] = 0.0  # the reference divides 0 by 0 cells
    assert float((scores - reference).abs().max()) <= 1e-5
    assert (scores[:, :5] == 0).all() and (scores[2] == 0).all()
    assert scores[:2, 5:].abs().min() > 0  # in-crop poses do score


def test_scored_cells_gather_the_valid_cells_with_weights_summing_to_the_mean_distinctiveness():
    inp = small_inputs()
    inp["valid"][1, 0, 4:] = False  # frame 1 has fewer valid cells: padded at zero weight
    cells = scored_cells(inp["G"], inp["C_logits"], inp["valid"], "valid_cells")
    count = inp["valid"].flatten(1).sum(1)
    assert cells.cells.shape == (2, int(count.max()), 2) and cells.G_unit.shape == (2, 8, int(count.max()))
    for b in range(2):
        rows, cols = torch.nonzero(inp["valid"][b, 0], as_tuple=True)  # row-major, as scored
        n = int(count[b])
        torch.testing.assert_close(cells.cells[b, :n], torch.stack([cols, rows], -1).float())
        torch.testing.assert_close(cells.weight[b].sum(), torch.sigmoid(inp["C_logits"][b, 0, rows, cols]).mean())
        assert (cells.weight[b, n:] == 0).all()
    torch.testing.assert_close(cells.G_unit.norm(dim=1), torch.ones(2, int(count.max())))
    everything = scored_cells(inp["G"], inp["C_logits"], inp["valid"], "grid_cells")
    assert everything.cells.shape == (2, 256, 2)
    torch.testing.assert_close(everything.weight.sum(1), torch.sigmoid(inp["C_logits"]).mean((1, 2, 3)))


def test_normalisations_agree_when_every_cell_is_valid():
    inp = small_inputs()
    inp["valid"] = torch.ones_like(inp["valid"])
    torch.testing.assert_close(
        score_poses(**inp, normalization="valid_cells"), score_poses(**inp, normalization="grid_cells")
    )


def test_true_pose_scores_highest():
    """G equal to the aerial patch under one pose: that pose scores the mean distinctiveness (1 with
    confident logits); every other pose scores less."""
    inp = small_inputs(batch=1, num=40, seed=3)
    true = 5
    inp["G"] = sample_patches(
        inp["F_aerial"], inp["poses_local"][:, true : true + 1], inp["T_local_feat"], (16, 16), inp["res_m_per_px"]
    )[:, 0]
    inp["C_logits"] = torch.full_like(inp["C_logits"], 20.0)
    scores = score_poses(**inp)[0]
    assert int(scores.argmax()) == true
    assert scores[true] == pytest.approx(1.0, abs=1e-5)
    assert scores.topk(2).values[1] < 0.9


@pytest.mark.parametrize("wrt", [("G", "C_logits", "F_aerial"), ("G", "poses_local"), ("poses_local",)])
def test_gradients_through_the_recomputed_chunks_equal_the_formula(wrt):
    inp = small_inputs()
    inp["F_aerial"][..., :6, :] = 0  # a blank strip inside the crop: zero samples must not give NaN gradients
    for key in wrt:
        inp[key] = inp[key].clone().requires_grad_(True)
    leaves = [inp[key] for key in wrt]
    budget = 3 * per_particle_bytes(inp, "valid_cells")  # 13 chunks, each recomputed in backward
    got = torch.autograd.grad(score_poses(**inp, memory_budget_bytes=budget).square().sum(), leaves)
    want = torch.autograd.grad(reference_scores(inp, "valid_cells").square().sum(), leaves)
    for a, b in zip(got, want):
        assert torch.isfinite(a).all()
        # Samples that barely reach into the blank strip have tiny norms, so d(f/‖f‖) ∝ 1/‖f‖ amplifies
        # float32 rounding there: compare relative to the gradient's scale.
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4 * float(b.abs().max()))


def test_shape_errors_name_the_argument():
    inp = small_inputs()
    with pytest.raises(ValueError, match=r"F_aerial must be \(B=2, D=8"):
        score_poses(**{**inp, "F_aerial": inp["F_aerial"][:, :4]})
    with pytest.raises(ValueError, match=r"poses_local must be \(B=2, N, 3\)"):
        score_poses(**{**inp, "poses_local": inp["poses_local"][0]})
    with pytest.raises(ValueError, match="normalization"):
        score_poses(**inp, normalization="all")


def test_chunk_size_follows_the_budget():
    kwargs = dict(batch=1, feature_dim=32, num_cells=224 * 224)
    per_particle = 224 * 224 * (2 * 32 + 8) * 4
    assert chunk_size_for_budget(0, **kwargs) == 1
    assert chunk_size_for_budget(10 * per_particle, **kwargs) == 10
    assert chunk_size_for_budget(256 * 2**20, **kwargs) == 18
    assert chunk_size_for_budget(256 * 2**20, **kwargs, device="cuda") == 18  # no cap off the CPU


def test_cpu_chunks_are_capped_to_the_cache_size():
    lite = dict(batch=1, feature_dim=16, num_cells=1709)  # the lite bench frame: 267 KiB per particle
    per_particle = 1709 * (2 * 16 + 8) * 4
    assert chunk_size_for_budget(256 * 2**20, **lite, device="cpu") == CPU_CHUNK_BYTES // per_particle == 7
    assert chunk_size_for_budget(per_particle, **lite, device=torch.device("cpu")) == 1  # a smaller budget holds
    assert chunk_size_for_budget(256 * 2**20, **lite) == 981


def test_working_memory_does_not_grow_with_the_particle_count(peak_cpu_bytes, scoring_inputs):
    """On CPU the chunks are capped at `CPU_CHUNK_BYTES` whatever the budget: scoring 8× more particles
    adds only their poses, float64 affines and scores (a few hundred bytes per particle), not working
    memory (one particle's samples are V · D · 4 ≈ 66 KiB here)."""
    peaks = {}
    for num in (64, 512):
        inputs = scoring_inputs(num, bev_cells=64, feature_dim=16, feature_px=48)
        inputs["valid"] = inputs["valid"] & (torch.arange(64)[:, None] > 40)  # ~25 % of the cells
        with torch.inference_mode():
            _, peaks[num] = peak_cpu_bytes(lambda inputs=inputs: score_poses(**inputs, memory_budget_bytes=2**30))
    assert peaks[512] < peaks[64] + 448 * 1024  # < 1 KiB per extra particle
    assert peaks[512] < 1.5 * CPU_CHUNK_BYTES


def test_working_memory_stays_within_the_budget_at_the_paper_size(peak_cpu_bytes, scoring_inputs):
    """At 224² × D = 32 one particle's patch is 6.1 MiB: N = 48 at once would hold 294 MiB of patches
    alone; chunked (every cell scored; on CPU one particle per chunk, the budget capped at
    `CPU_CHUNK_BYTES`) the working memory is one chunk's."""
    budget, num = 32 * 2**20, 48
    inputs = scoring_inputs(num)
    with torch.inference_mode():
        scores, peak = peak_cpu_bytes(
            lambda: score_poses(**inputs, normalization="grid_cells", memory_budget_bytes=budget)
        )
    assert scores.shape == (1, num) and torch.isfinite(scores).all()
    chunk_bytes = 224 * 224 * (2 * 32 + 8) * 4  # one particle: more than the CPU cap
    frame_bytes = 224 * 224 * 32 * 4  # the unit BEV features of the scored cells, held for the frame
    assert chunk_size_for_budget(budget, batch=1, feature_dim=32, num_cells=224 * 224, device="cpu") == 1
    all_patches = num * 32 * 224 * 224 * 4
    assert all_patches > 10 * (chunk_bytes + frame_bytes)
    # The probe sees the chunk's tensors and the frame's constants, and only those.
    assert 0.25 * chunk_bytes < peak < 1.25 * (chunk_bytes + frame_bytes)


def scoring_peak_mib(with_grad: bool, num: int) -> float:
    """How far 2 calls of `score_poses` on N = `num` particles raise the peak resident set (MiB), at the
    lite shape: ~1 640 scored cells of 128², D = 16, a 96² map, 7 particles (1.9 MiB) per chunk; with
    gradients into G, C and F or without. One call on 8 particles before makes the one-off allocations
    of a first call (thread pools, kernel tables)."""
    torch.set_num_threads(1)
    inputs = small_inputs(batch=1, num=num, channels=16, bev=128, feat=96)
    inputs["valid"] = torch.rand(1, 1, 128, 128, generator=torch.Generator().manual_seed(1)) < 0.1
    leaves = [inputs[key].requires_grad_(with_grad) for key in ("G", "C_logits", "F_aerial")]

    def score(poses_local: torch.Tensor) -> None:
        with torch.set_grad_enabled(with_grad):
            scores = score_poses(**{**inputs, "poses_local": poses_local})
            if with_grad:
                torch.autograd.grad(scores.sum(), leaves)

    score(inputs["poses_local"][:, :8])
    return peak_memory_mib(lambda: [score(inputs["poses_local"]) for _ in range(2)], torch.device("cpu"))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the resident set from /proc")
def test_scoring_many_chunks_keeps_the_resident_set_flat():
    """1024 particles in 147 chunks raise the peak resident set by about one chunk's working memory (and,
    under autograd, the gradients' buffers), with or without gradients. A per-chunk result kept alive
    between the chunks' freed temporaries (a list of chunk scores, a `torch.utils.checkpoint` node per
    chunk) fragments glibc's heap, which then grows by up to a chunk per chunk: 60–80 MiB here, each way.
    Measured in a fresh interpreter (inference first, then autograd), since the heap an earlier test
    left behind can hide the growth."""
    code = (
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import test_scoring; "
        "print(test_scoring.scoring_peak_mib(False, 1024), test_scoring.scoring_peak_mib(True, 1024))"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300)
    inference_mib, autograd_mib = (float(v) for v in run.stdout.split()[-2:])
    assert inference_mib < 16 and autograd_mib < 16
