"""The synthetic world's static layout: presets, terrain, trails and their regions, routes, sensors."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.spatial import cKDTree

from bevpf_core.data.world.aerial import splat_objects
from bevpf_core.data.world.cover import KIND_BUSH, KIND_CROWN, KIND_ROCK
from bevpf_core.data.world.generate import canopy_share_on_trails, route_sensors
from bevpf_core.data.world.presets import PRESETS, DriveConfig, OdometryConfig, WorldConfig, preset
from bevpf_core.data.world.raster import Grid, sample_bilinear, stream_rng
from bevpf_core.data.world.routes import plan_routes
from bevpf_core.data.world.scene import make_world
from bevpf_core.data.world.sensors import dead_reckoning_drift, simulate_gps, simulate_odometry
from bevpf_core.data.world.shading import make_textures
from bevpf_core.data.world.trails import DIST_UNIT_M, REGION_TRAIN, REGION_UNSEEN

SEEDS = [0, 1, 2, 3]


@pytest.fixture(scope="module", params=SEEDS)
def small_world(request):
    config = preset("small")
    world = make_world(config, request.param)
    routes = plan_routes(world.trails, config.drive, config.camera.rate_hz, request.param)
    return world, routes


# ------------------------------------------------------------------------------------------ configs


def test_presets_validate_and_unknown_names_fail():
    for name in PRESETS:
        config = preset(name)
        assert config.name == name
        assert WorldConfig.model_validate(config.model_dump()) == config
    with pytest.raises(ValueError, match="unknown world preset 'nope'.*canopy, demo, small"):
        preset("nope")


def test_config_rejects_unknown_keys_bad_ranges_and_non_utm_zones():
    with pytest.raises(ValidationError, match="sizze_m"):
        WorldConfig.model_validate({"sizze_m": [100, 100]})
    with pytest.raises(ValidationError, match="length_m: lower bound 900.0 exceeds upper bound 500.0"):
        DriveConfig(length_m=(900.0, 500.0))
    with pytest.raises(ValidationError, match="EPSG:3857 is not a WGS 84 UTM zone"):
        WorldConfig(epsg=3857)


def test_field_docstrings_become_descriptions():
    assert "Range of route lengths" in DriveConfig.model_fields["length_m"].description


def test_demo_preset_meets_its_budget_figures():
    config = preset("demo")
    assert config.size_m == (1000.0, 1000.0)
    drive = config.drive
    assert drive.num_train + drive.num_seen_test + drive.num_unseen_test >= 6
    assert 500.0 <= drive.length_m[0] and drive.length_m[1] <= 1500.0
    assert config.camera.rate_hz >= 3.0
    assert config.epsg == 32617 and config.aerial_res_m_per_px == 0.3
    assert config.aerial != config.ground  # the aerial is captured in another season and light


# ------------------------------------------------------------------------------------------ layout


def test_world_is_deterministic_in_the_seed():
    config = preset("small")
    a, b, c = make_world(config, 5), make_world(config, 5), make_world(config, 6)
    np.testing.assert_array_equal(a.terrain.z_m, b.terrain.z_m)
    np.testing.assert_array_equal(a.cover.soil, b.cover.soil)
    np.testing.assert_array_equal(a.objects.centre, b.objects.centre)
    assert not np.array_equal(a.terrain.z_m, c.terrain.z_m)
    assert not np.array_equal(a.trails.nodes_xy, c.trails.nodes_xy)


def test_terrain_has_gentle_relief(small_world):
    world, _ = small_world
    z = world.terrain.z_m
    assert 1.5 < z.std() < 4.5
    assert world.terrain.max_slope < 0.35
    # Bilinear sampling reproduces the grid values at pixel centres.
    xs, ys = world.terrain.grid.centres()
    np.testing.assert_allclose(world.terrain.height(xs[3:6], np.full(3, ys[7])), z[7, 3:6], atol=1e-5)


def test_ground_cover_and_objects(small_world):
    world, _ = small_world
    obj = world.objects
    assert obj.count(KIND_CROWN) == obj.num_trees > 100
    assert obj.count(KIND_BUSH) > 50 and obj.count(KIND_ROCK) > 20
    cfg = world.config.cover
    # Trunks stand clear of the trails; bushes and rocks are off the trail surface.
    edge = world.cover.trail_edge_m(obj.trunk_base[:, 0], obj.trunk_base[:, 1])
    assert edge.min() >= cfg.trunk_clearance_m - DIST_UNIT_M - world.cover.grid.res_m
    low = obj.kind != KIND_CROWN
    edge = world.cover.trail_edge_m(obj.centre[low, 0], obj.centre[low, 1])
    assert edge.min() > 0.0
    # Crowns sit on trunks and never touch the ground.
    crown_bottom = obj.centre[: obj.num_trees, 2] - obj.radii[: obj.num_trees, 2]
    assert np.all(crown_bottom - obj.trunk_base[:, 2] >= 2.5 - 1e-4)
    # The cover has both grass and bare soil.
    soil = world.cover.soil / 255.0
    assert 0.03 < (soil > 0.5).mean() < 0.4


def test_trail_network_is_a_connected_planar_graph_with_two_regions(small_world):
    world, _ = small_world
    net = world.trails
    assert len(net.edges) >= len(net.nodes_xy)  # loops exist
    for line, (a, b) in zip(net.polylines, net.edges, strict=True):
        np.testing.assert_allclose(line[0], net.nodes_xy[a])
        np.testing.assert_allclose(line[-1], net.nodes_xy[b])
    for region in (REGION_TRAIN, REGION_UNSEEN):
        members = net.edge_region == region
        ends = net.node_region[net.edges[members]]
        assert np.all(ends == region)
        assert members.sum() >= 3
    # The trail raster: the centrelines are at distance ~0.
    line = net.polylines[0]
    dist = sample_bilinear(world.cover.trail_dist, world.cover.grid, line[:, 0], line[:, 1]) * DIST_UNIT_M
    assert np.median(dist) < world.cover.grid.res_m


def test_routes_keep_to_their_regions_and_unseen_routes_share_no_trail_with_train(small_world):
    world, routes = small_world
    net = world.trails
    train = [r for r in routes if r.split == "train"]
    seen = [r for r in routes if r.split == "seen_test"]
    unseen = [r for r in routes if r.split == "unseen_test"]
    assert train and seen and unseen
    train_trails = {e for r in train for e in r.trails}
    for r in train + seen:
        assert np.all(net.edge_region[list(r.trails)] == REGION_TRAIN)
    for r in seen:
        assert set(r.trails) <= train_trails
    for r in unseen:
        assert np.all(net.edge_region[list(r.trails)] == REGION_UNSEEN)
        assert not set(r.trails) & train_trails
        # … and geometrically: no unseen-test pose comes within 10 m of a train pose.
        dist, _ = cKDTree(np.concatenate([t.path_xy for t in train])).query(r.pose_local[:, :2])
        assert dist.min() > 10.0
    # Seen-test routes overlap train routes: most of their path lies on a train route's path.
    tree = cKDTree(np.concatenate([t.path_xy for t in train]))
    for r in seen:
        dist, _ = tree.query(r.path_xy)
        assert (dist < 5.0).mean() > 0.8


def test_routes_are_driven_at_realistic_speeds(small_world):
    world, routes = small_world
    drive = world.config.drive
    rate = world.config.camera.rate_hz
    for r in routes:
        assert drive.length_m[0] - 1.0 <= r.length_m <= drive.length_m[1] + 10.0
        np.testing.assert_allclose(np.diff(r.t_s), 1.0 / rate, atol=1e-9)
        assert r.speed_mps[0] == pytest.approx(0.0, abs=0.05)
        assert r.speed_mps.max() <= drive.cruise_speed_mps[1] * 1.5
        step = np.diff(r.pose_local[:, :2], axis=0)
        speed = np.linalg.norm(step, axis=1) * rate
        assert 1.5 < speed.mean() < drive.cruise_speed_mps[1]
        # Speed changes respect the acceleration limits (with a margin for the frame sampling).
        assert np.abs(np.diff(speed)).max() * rate < 1.5 * max(drive.accel_mps2, drive.decel_mps2) + 0.2
        # Headings follow the direction of motion (no sideslip).
        moving = speed > 0.5
        motion_yaw = np.arctan2(step[:, 1], step[:, 0])
        mid_yaw = r.pose_local[:-1, 2] + 0.5 * np.angle(np.exp(1j * np.diff(r.pose_local[:, 2])))
        err = np.angle(np.exp(1j * (motion_yaw - mid_yaw)))[moving]
        assert np.abs(err).max() < np.radians(5.0)
        # Lateral acceleration stays near the limit or below (curvature-limited speed).
        dyaw = np.angle(np.exp(1j * np.diff(r.pose_local[:, 2]))) * rate
        lat = np.abs(dyaw * speed)
        assert np.percentile(lat, 99) < 1.5 * drive.lat_accel_mps2


def test_routes_are_deterministic_and_independent_per_route():
    config = preset("small")
    world = make_world(config, 1)
    a = plan_routes(world.trails, config.drive, config.camera.rate_hz, 1)
    b = plan_routes(world.trails, config.drive, config.camera.rate_hz, 1)
    for ra, rb in zip(a, b, strict=True):
        np.testing.assert_array_equal(ra.pose_local, rb.pose_local)
        assert ra.trails == rb.trails


# ------------------------------------------------------------------------------------------ sensors


def test_dead_reckoning_drift_of_a_pure_scale_error_is_the_scale_error():
    t = np.linspace(0.0, 100.0, 101)
    gt = np.stack([t, np.zeros_like(t), np.zeros_like(t)], axis=1)
    odom = gt * np.array([1.04, 1.0, 1.0])
    assert dead_reckoning_drift(gt, odom) == pytest.approx(0.04)
    # Starting pose and odometry frame do not matter.
    gt_rot = np.stack([10 + t * np.cos(1.0), 5 + t * np.sin(1.0), np.full_like(t, 1.0)], axis=1)
    assert dead_reckoning_drift(gt_rot, odom) == pytest.approx(0.04)
    with pytest.raises(ValueError, match="matching"):
        dead_reckoning_drift(gt, odom[:10])


def test_odometry_drifts_at_least_five_percent_on_every_route(small_world):
    world, routes = small_world
    for r in routes:
        sensors = route_sensors(world, r)
        assert sensors.odom_pose.shape == r.pose_local.shape
        np.testing.assert_array_equal(sensors.odom_pose[0], [0.0, 0.0, 0.0])
        # Recompute the drift from the poses themselves (independently of the generator's bookkeeping).
        assert dead_reckoning_drift(r.pose_local, sensors.odom_pose) == pytest.approx(sensors.drift_frac)
        assert 0.05 <= sensors.drift_frac <= world.config.odometry.drift_frac[1]


def test_odometry_increments_are_close_to_the_truth_step_by_step():
    config = preset("small")
    world = make_world(config, 0)
    route = plan_routes(world.trails, config.drive, config.camera.rate_hz, 0)[0]
    odom, errors, _ = simulate_odometry(route.pose_local, config.odometry, stream_rng(0, "t"))
    step_true = np.linalg.norm(np.diff(route.pose_local[:, :2], axis=0), axis=1)
    step_odom = np.linalg.norm(np.diff(odom[:, :2], axis=0), axis=1)
    ratio = step_odom.sum() / step_true.sum()
    assert ratio == pytest.approx(1.0 + errors.scale, abs=0.01)
    assert abs(errors.scale) >= config.odometry.scale_error_frac[0]


def test_odometry_fails_clearly_when_the_drift_range_cannot_be_met():
    t = np.linspace(0.0, 20.0, 21)
    gt = np.stack([t, np.zeros_like(t), np.zeros_like(t)], axis=1)
    config = OdometryConfig(
        scale_error_frac=(0.0, 0.001),
        heading_drift_rad_per_m=(0.0, 1e-6),
        heading_walk_rad_per_sqrt_m=0.0,
        noise_frac=0.0,
        drift_frac=(0.5, 0.6),
    )
    with pytest.raises(ValueError, match="no error draw .* drift within"):
        simulate_odometry(gt, config, np.random.default_rng(0))


def test_gps_noise_has_the_stated_covariance():
    from bevpf_core.data.world.presets import GpsConfig

    config = GpsConfig(bias_sigma_m=2.0, correlation_time_s=5.0, white_sigma_m=1.0)
    n = 20000
    t = np.arange(n) * 1.0  # 4000 correlation times: the sample std is within a few % of the truth
    truth = np.zeros((n, 2))
    fixes, cov = simulate_gps(truth, t, config, np.random.default_rng(0))
    np.testing.assert_allclose(cov, np.eye(2) * 5.0)
    std = fixes.std(axis=0)
    np.testing.assert_allclose(std, np.sqrt(5.0), rtol=0.06)
    # The bias is correlated: consecutive errors are alike (lag-1 correlation e^{-1/5}·4/5 ≈ 0.65).
    lag1 = np.corrcoef(fixes[:-1, 0], fixes[1:, 0])[0, 1]
    assert lag1 == pytest.approx(np.exp(-1 / 5) * 4 / 5, abs=0.05)


# ------------------------------------------------------------------------------------------ canopy


def test_canopy_preset_hides_at_least_30_percent_of_the_trails():
    config = preset("canopy")
    world = make_world(config, 0)
    view = splat_objects(world, make_textures(0))
    share = canopy_share_on_trails(world, view.kind == KIND_CROWN)
    assert share >= 0.30
    # … and the demo preset much less (it has open land).
    small = make_world(preset("small"), 0)
    small_share = canopy_share_on_trails(small, splat_objects(small, make_textures(0)).kind == KIND_CROWN)
    assert small_share < share


def test_grid_geometry_matches_the_north_up_convention():
    grid = Grid.covering((30.0, 20.0), 0.5)
    assert grid.shape == (40, 60)
    col, row = grid.to_px(np.array(0.25), np.array(19.75))  # centre of the north-west pixel
    assert (float(col), float(row)) == (0.5, 0.5)
    raster = np.arange(40 * 60, dtype=np.float32).reshape(40, 60)
    xs, ys = grid.centres()
    assert sample_bilinear(raster, grid, np.array([xs[10]]), np.array([ys[3]]))[0] == raster[3, 10]
