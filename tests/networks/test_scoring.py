"""Particle scoring: the formula, the two normalisations, chunking, gradients and working memory."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from bevpf_core.networks.patch_sampler import feature_transform, sample_patches
from bevpf_core.networks.scoring import chunk_size_for_budget, score_poses

T_LOCAL_CROP = torch.tensor([[0.5, 0.0, -20.0], [0.0, -0.5, 20.0], [0.0, 0.0, 1.0]])  # 80 px crop, 40 m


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


def test_gradients_through_the_recomputed_chunks_equal_the_formula():
    inp = small_inputs()
    inp["F_aerial"][..., :6, :] = 0  # a blank strip inside the crop: zero samples must not give NaN gradients
    for key in ("G", "C_logits", "F_aerial"):
        inp[key] = inp[key].clone().requires_grad_(True)
    leaves = [inp["G"], inp["C_logits"], inp["F_aerial"]]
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


def test_working_memory_stays_within_the_budget_at_the_paper_size(peak_cpu_bytes, scoring_inputs):
    """At 224² × D = 32 one particle's patch is 6.1 MiB: N = 48 at once would hold 294 MiB of patches
    alone; chunked (2 particles per 32 MiB chunk, every cell scored) the working memory stays within
    the budget."""
    budget, num = 32 * 2**20, 48
    inputs = scoring_inputs(num)
    with torch.inference_mode():
        scores, peak = peak_cpu_bytes(
            lambda: score_poses(**inputs, normalization="grid_cells", memory_budget_bytes=budget)
        )
    assert scores.shape == (1, num) and torch.isfinite(scores).all()
    all_patches = num * 32 * 224 * 224 * 4
    assert all_patches > 8 * budget
    assert 0.25 * budget < peak < 1.25 * budget  # the probe sees the chunk's tensors, and only those
