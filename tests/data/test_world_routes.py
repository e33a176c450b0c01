"""`generate_world(routes=...)`: writing a subset of a world's routes gives those routes exactly as in the whole world."""

from __future__ import annotations

import pytest

from bevpf_core.data.bag_files import read_sidecar
from bevpf_core.data.dataset import DATASET_NAME, load_dataset
from bevpf_core.data.world.generate import WORLD_RECORD_NAME, generate_world, load_world_record
from bevpf_core.data.world.presets import WorldConfig, preset

SEED = 3


def three_route_config() -> WorldConfig:
    """The `small` preset cut to a 200 m world with three ~35 m routes (a few seconds)."""
    values = preset("small").model_dump()
    values.update(name="routes_test", size_m=(200.0, 200.0))
    values["trails"].update(node_spacing_m=40.0, max_edge_m=100.0)
    values["drive"].update(num_train=3, num_seen_test=0, num_unseen_test=0, length_m=(30.0, 40.0))
    return WorldConfig.model_validate(values)


@pytest.mark.slow
def test_a_subset_of_routes_is_the_same_as_in_the_whole_world(tmp_path):
    config = three_route_config()
    whole = generate_world(config, SEED, tmp_path / "whole", workers=1, progress=False)
    names = [r.name for r in whole.routes]
    chosen = [names[-1], names[1]]  # any order; written in the world's order
    part = generate_world(config, SEED, tmp_path / "part", workers=1, progress=False, routes=chosen)
    assert [r.name for r in part.routes] == [names[1], names[-1]]
    by_name = {r.name: r for r in whole.routes}
    for route in part.routes:
        assert route == by_name[route.name]  # frames_sha256, start time, splits, lengths, odometry errors
        assert read_sidecar(tmp_path / "part" / route.bag) == read_sidecar(tmp_path / "whole" / route.bag)
    assert sorted(p.name for p in (tmp_path / "part" / "bags").iterdir() if p.is_dir()) == sorted(chosen)
    assert load_world_record(tmp_path / "part") == part
    assert load_dataset(tmp_path / "part").names() == [names[1], names[-1]]
    assert part.map == whole.map and part.config == whole.config
    assert (tmp_path / "part" / "aerial.tif").read_bytes() == (tmp_path / "whole" / "aerial.tif").read_bytes()


def test_unknown_or_empty_route_lists_are_errors_before_anything_is_written(tmp_path):
    out = tmp_path / "world"
    with pytest.raises(ValueError, match=r"routes: 'route_42' not in the 'small' world \(its routes: route_00, "):
        generate_world("small", SEED, out, workers=1, progress=False, routes=["route_00", "route_42"])
    assert not any((out / name).exists() for name in (DATASET_NAME, WORLD_RECORD_NAME, "aerial.tif"))
    for bad in ([], "route_00"):
        with pytest.raises(ValueError, match="routes: expected a non-empty list of route names"):
            generate_world("small", SEED, tmp_path / "other", workers=1, progress=False, routes=bad)
