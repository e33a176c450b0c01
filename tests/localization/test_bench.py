"""`bevpf bench` on the lite model with a tiny particle list writes JSON and Markdown (no timing is asserted)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from app import cli
from bevpf_core.localization.bench import MODULES, BenchResult, bench_frame, check_targets, format_markdown


def test_bench_frame_sees_flat_ground_ahead():
    frame = bench_frame(np.random.default_rng(0))
    assert frame.rgb.shape == (192, 256, 3) and frame.depth_m.shape == (192, 256)
    assert np.all(frame.depth_m[:60] == 0)  # above the horizon (10° pitch, 45° half field of view)
    bottom = frame.depth_m[-1, 128]
    # The bottom row looks 10° + atan(95.5 / 128) ≈ 46.7° down from 1.5 m: ground ~1.4 m ahead.
    assert 1.0 < bottom < 2.0
    assert np.all(np.diff(frame.depth_m[100:, 128]) < 0)  # nearer towards the bottom


def test_bench_cli_writes_json_and_markdown(tmp_path, capsys):
    out = tmp_path / "bench"
    rc = cli.main(["bench", "--model", "lite", "--particles", "8,16", "--repeats", "1", "--warmup", "0",
                   "--threads", "1", "--out", str(out), "--quiet"])
    assert rc == 0
    data = json.loads((out / "bench.json").read_text())
    assert data["model"] == "lite" and data["threads"] == 1 and data["particle_counts"] == [8, 16]
    assert set(data["modules_ms"]) == set(MODULES)
    assert all(math.isfinite(v) and v > 0 for v in data["modules_ms"].values())
    assert [row["num_particles"] for row in data["scaling"]] == [8, 16]
    for row in data["scaling"]:
        for key in ("patch_sampler", "scoring_head", "resampling", "frame_cached", "total_cached_ms"):
            assert math.isfinite(row[key]) and row[key] > 0
        assert row["total_uncached_ms"] > row["total_cached_ms"]
        assert 0 <= row["score_peak_mib"] < 64  # a few chunks' working memory, not a heap that grew
    assert data["score_check_max_abs_diff"] < 1e-5  # the timed pieces compute BevPatchNet.score
    assert 0.0 < data["valid_cell_frac"] < 0.5
    markdown = (out / "bench.md").read_text()
    sections = (
        "## Targets", "Ground encoder", "BEV mapper", "Scoring head", "Resampling", "Scaling with N", "| 16 |",
        "scoring peak MiB",
    )
    for text in sections:
        assert text in markdown
    # N = 8, 16 measure neither target's particle counts: both say so rather than pass.
    assert [t["status"] for t in data["targets"]] == ["not measured", "not measured"]
    assert data["score_chunk"] >= 1
    assert "1 torch threads" in markdown
    assert "written:" in capsys.readouterr().out


def bench_result(model: str, frame_ms: dict[int, float]) -> BenchResult:
    """A `BenchResult` with the given end-to-end frame times (ms) per N; the other figures are 1 ms."""
    modules = dict.fromkeys(MODULES, 1.0)
    scaling = [
        dict(num_particles=n, patch_sampler=1.0, scoring_head=1.0, resampling=1.0, total_cached_ms=ms,
             total_uncached_ms=ms + 1, frame_cached=ms, aerial_recomputed=0.0, score_peak_mib=1.0, peak_mib=1.0)
        for n, ms in frame_ms.items()
    ]
    return BenchResult(model=model, params_m=1.0, score_budget_mib=256.0, score_chunk=7, device="cpu", threads=1,
                       load_avg=(0.1, 0.1), repeats=1, warmup=0, particle_counts=list(frame_ms),
                       valid_cell_frac=0.1, modules_ms=modules, scaling=scaling, frame_per_frame_ms=300.0,
                       score_check_max_abs_diff=0.0, environment={"cpu_count": "2", "torch": "x"})


@pytest.mark.parametrize(
    ("model", "frame_ms", "statuses"),
    [
        pytest.param("lite", {128: 150.0, 512: 170.0, 1024: 299.0}, ["PASS", "PASS"], id="both-met"),
        pytest.param("lite", {128: 201.0, 1024: 403.0}, ["MISS", "MISS"], id="both-missed"),
        pytest.param("lite", {1024: 150.0}, ["not measured", "not measured"], id="no-N128"),
        pytest.param("paper", {128: 400.0, 1024: 700.0}, ["n/a", "PASS"], id="rate-is-lite's-target"),
    ],
)
def test_targets_are_computed_from_the_cached_frame_times(model, frame_ms, statuses):
    result = bench_result(model, frame_ms)
    targets = check_targets(result)
    assert [t.status for t in targets] == statuses
    if 128 in frame_ms:
        assert f"{1e3 / frame_ms[128]:.2f} Hz" in targets[0].measured
    if 1024 in frame_ms and 128 in frame_ms:
        assert targets[1].measured.startswith(f"{frame_ms[1024] / frame_ms[128]:.2f} ×")
    markdown = format_markdown(result)
    for t in targets:
        assert f"| {t.target} | {t.measured} | **{t.status}** |" in markdown


def test_bench_cli_rejects_bad_arguments(capsys):
    assert cli.main(["bench", "--model", "huge", "--particles", "8"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--model 'huge'" in err[0]
    with pytest.raises(SystemExit):
        cli.main(["bench", "--particles", "8,-1"])
