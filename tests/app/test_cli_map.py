"""`bevpf map prepare` / `bevpf map info` on a real orthophoto, and their errors."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from app.cli import main
from bevpf_core.geo import GeoMap


def test_prepare_converts_a_real_non_utm_orthophoto_into_a_cog_that_opens_as_is(tmp_path, real_data_dir, capsys):
    source = shutil.copy2(real_data_dir / "orthophotos" / "blacksburg_farm_utm17n_0.85m.tif", tmp_path / "farm.tif")
    assert main(["map", "prepare", str(source), "--out", str(tmp_path / "maps" / "farm.tif"), "--res", "native",
                 "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "EPSG:32617" in out and "reprojected" in out and "overviews 2" in out  # NAD83 / UTM 17N → WGS 84
    prepared = GeoMap.open(tmp_path / "maps" / "farm.tif")
    assert not prepared.source.reprojected and prepared.overviews and prepared.zone == "17N"
    assert prepared.res_m_per_px == pytest.approx(0.8467, abs=1e-3)
    assert not (tmp_path / ".bevpf-cache").exists()  # prepare writes only where it is told
    image, valid = prepared.full_raster()
    assert valid.mean() > 0.95 and image[valid].mean() > 40  # a real photograph, not an empty grid

    assert main(["map", "info", str(tmp_path / "maps" / "farm.tif")]) == 0
    info = capsys.readouterr().out
    assert "UTM 17N" in info and "tiled (512 × 512 px blocks)" in info and "reads it as it is" in info
    assert main(["map", "info", str(source)]) == 0
    assert "converts it once to UTM EPSG:32617" in capsys.readouterr().out


def test_prepared_map_equals_what_open_converts(tmp_path, real_data_dir):
    source = real_data_dir / "deepforest" / "savanna_trail_epsg3395_0.1m.tif"
    assert main(["map", "prepare", str(source), "--out", str(tmp_path / "s.tif"), "--res", "0.2", "--quiet"]) == 0
    a = GeoMap.open(tmp_path / "s.tif")
    b = GeoMap.open(source, res_m_per_px=0.2, cache_dir=tmp_path / "cache")
    assert a.bounds_utm == b.bounds_utm
    np.testing.assert_array_equal(a.full_raster()[0], b.full_raster()[0])


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["map", "prepare", "{tmp}/missing.tif", "--out", "{tmp}/o.tif"], "missing.tif does not exist"),
        (["map", "prepare", "{tmp}/not_a_tiff.tif", "--out", "{tmp}/o.tif"], "not_a_tiff.tif is not a readable raster"),
        (["map", "info", "{tmp}"], "is not a file"),
    ],
)
def test_bad_input_names_the_file(tmp_path, capsys, argv, message):
    (tmp_path / "not_a_tiff.tif").write_text("hello")
    assert main([a.format(tmp=tmp_path) for a in argv]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("res", ["0", "-1", "nan", "fine"])
def test_bad_resolution_is_refused_by_the_parser(tmp_path, capsys, res):
    with pytest.raises(SystemExit):
        main(["map", "prepare", str(tmp_path / "a.tif"), "--out", str(tmp_path / "b.tif"), "--res", res])
    assert "--res" in capsys.readouterr().err
