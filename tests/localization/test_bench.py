"""`bevpf bench` on the lite model with a tiny particle list writes JSON and Markdown (no timing is asserted)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from app import cli
from bevpf_core.localization.bench import MODULES, bench_frame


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
    assert data["score_check_max_abs_diff"] < 1e-5  # the timed pieces compute BevPatchNet.score
    assert 0.0 < data["valid_cell_frac"] < 0.5
    markdown = (out / "bench.md").read_text()
    for text in ("Ground encoder", "BEV mapper", "Scoring head", "Resampling", "Scaling with N", "| 16 |"):
        assert text in markdown
    assert "1 torch threads" in markdown
    assert "written:" in capsys.readouterr().out


def test_bench_cli_rejects_bad_arguments(capsys):
    assert cli.main(["bench", "--model", "huge", "--particles", "8"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--model 'huge'" in err[0]
    with pytest.raises(SystemExit):
        cli.main(["bench", "--particles", "8,-1"])
