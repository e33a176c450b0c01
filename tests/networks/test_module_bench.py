"""`bevpf bench --per-module`: architectures side by side, stage by stage (no timing is asserted)."""

from __future__ import annotations

import json
import math

import yaml

from app import cli
from bevpf_core.localization.module_bench import MODULE_STAGES


def test_per_module_bench_compares_two_architectures(tmp_path, tiny_model_config):
    """Two tiny architectures differing as `paper` and `paper_fast` do: each stage is timed and measured for
    each, with the lifted points and parameters that tell them apart."""
    fast = tiny_model_config(name="fast", bev_cells=64, aerial_crop_px=256)
    exact = tiny_model_config(
        name="exact", bev_cells=64, aerial_crop_px=256, lift_upsample=4, lift_weight_net="conv3x3",
        bev_residual_blocks=2, bev_attention_blocks=1, bev_attention_heads=4,
    )  # fmt: skip
    paths = []
    for config in (exact, fast):
        path = tmp_path / f"{config.name}.yaml"
        path.write_text(yaml.safe_dump(config.model_dump(mode="json")))
        paths.append(str(path))
    out = tmp_path / "bench"
    rc = cli.main(["bench", "--per-module", "--model", ",".join(paths), "--particles", "8,16", "--repeats", "1",
                   "--warmup", "0", "--threads", "1", "--out", str(out), "--quiet"])  # fmt: skip
    assert rc == 0
    data = json.loads((out / "modules_exact.json").read_text())
    assert [m["model"] for m in data["models"]] == ["exact", "fast"] and data["particle_counts"] == [8, 16]
    keys = {*MODULE_STAGES[:-1], "sampler_scoring@8", "sampler_scoring@16"}
    for m in data["models"]:
        assert set(m["ms"]) == set(m["peak_mib"]) == keys
        assert all(math.isfinite(v) and v > 0 for v in m["ms"].values())
        assert all(v >= 0 for v in m["peak_mib"].values()) and m["peak_mib"]["lift_splat"] > 0
        assert 0 < m["valid_cell_frac"] < 0.5
    exact_m, fast_m = data["models"]
    assert (exact_m["lifted_points"], fast_m["lifted_points"]) == (64 * 64, 16 * 16)
    assert exact_m["params_m"]["bev_encoder"] > fast_m["params_m"]["bev_encoder"]  # attention vs a third block
    markdown = (out / "modules_exact.md").read_text()
    for text in ("| Lift-splat (BEV mapper) |", "| Patch sampler + scoring head, N = 16 |", "`fast` ÷ `exact`",
                 "| `lift_weight_net` | conv3x3 | mlp |", "| lifted points per frame | 4,096 | 256 |"):
        assert text in markdown
