"""`bevpf bench --map-km2`: its table and target verdicts, and its argument errors (the measurement
itself is the benchmark command, docs/results/bench/bench_map_scale.md)."""

from __future__ import annotations

import pytest

from app.cli import main
from app.scale_bench import MapScaleRow, format_map_scale


def _row(area: float, open_s: float = 0.3, frame_ms: float = 80.0, load_mb: float = 1.0, rss: float = 1100.0):
    return MapScaleRow(area_km2=area, side_px=1, file_mb=1.0, open_s=open_s, frame_ms=frame_ms, load_mb=load_mb,
                       console_peak_rss_mb=rss, frames=40)


def test_targets_are_judged_on_the_largest_and_smallest_maps():
    good = format_map_scale([_row(1), _row(100, frame_ms=86.0)])
    assert good.count("| met |") == 4 and "NOT met" not in good
    bad = format_map_scale([_row(1), _row(100, open_s=2.5, frame_ms=90.0, load_mb=6.0, rss=1600.0)])
    assert bad.count("NOT met") == 4


@pytest.mark.parametrize("value", ["0", "1,-3", "ten", ""])
def test_bad_areas_are_refused(capsys, value):
    with pytest.raises(SystemExit):
        main(["bench", "--map-km2", value])
    assert "--map-km2" in capsys.readouterr().err
