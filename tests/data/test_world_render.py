"""The ground RGB-D renderer and the orthophoto: geometry of depth, occlusion, appearance."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bevpf_core.data.world.aerial import cast_shadows, render_orthophoto, splat_objects
from bevpf_core.data.world.assets import build_assets
from bevpf_core.data.world.bench import benchmark_render
from bevpf_core.data.world.cover import KIND_CROWN, KIND_ROCK, Objects
from bevpf_core.data.world.palette import Sun
from bevpf_core.data.world.presets import (
    AppearanceConfig,
    CameraConfig,
    CoverConfig,
    TerrainConfig,
    WorldConfig,
    preset,
)
from bevpf_core.data.world.raster import Grid
from bevpf_core.data.world.render import Camera, GroundRenderer, robot_attitude, single_threaded
from bevpf_core.data.world.scene import make_world
from bevpf_core.data.world.shading import make_textures

_EMPTY_COVER = CoverConfig(forest_frac=0.0, open_tree_prob=0.0, bush_density_per_ha=0.0, rock_density_per_ha=0.0)


def _bare_world(relief_m: float, camera: CameraConfig, seed: int = 0):
    config = WorldConfig(
        name="bare",
        size_m=(300.0, 300.0),
        terrain=TerrainConfig(relief_m=relief_m),
        trails=preset("small").trails,
        cover=_EMPTY_COVER,
        camera=camera,
    )
    return make_world(config, seed)


def _renderer(world, camera: Camera | None = None) -> GroundRenderer:
    textures = make_textures(world.seed)
    lit = np.full(world.cover.grid.shape, 255, np.uint8)
    return GroundRenderer(world, textures, lit, camera)


def _one_object(world, centre, radii, kind, trunk=None) -> Objects:
    n_trees = 1 if trunk is not None else 0
    return Objects(
        centre=np.array([centre], np.float32),
        radii=np.array([radii], np.float32),
        kind=np.array([kind], np.uint8),
        tint=np.array([0.5], np.float32),
        trunk_base=np.array([trunk[0]] if trunk else np.zeros((0, 3)), np.float32).reshape(n_trees, 3),
        trunk_radius=np.array([trunk[1]] if trunk else [], np.float32),
        trunk_height=np.array([trunk[2]] if trunk else [], np.float32),
    )


def test_camera_intrinsics_and_extrinsic():
    cam = Camera.of(
        CameraConfig(width_px=200, height_px=100, hfov_deg=90.0, height_m=1.5, pitch_deg=10.0, forward_m=0.4)
    )
    assert cam.K[0, 0] == pytest.approx(100.0) and cam.K[1, 1] == pytest.approx(100.0)
    assert (cam.K[0, 2], cam.K[1, 2]) == (99.5, 49.5)  # pixel centres at integers
    R = cam.T_robot_camera[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    p = np.radians(10.0)
    np.testing.assert_allclose(R[:, 2], [np.cos(p), 0.0, -np.sin(p)], atol=1e-12)  # optical axis, pitched down
    np.testing.assert_allclose(R[:, 0], [0.0, -1.0, 0.0], atol=1e-12)  # image right = robot right
    np.testing.assert_allclose(cam.T_robot_camera[:3, 3], [0.4, 0.0, 1.5])
    assert Camera.of(CameraConfig(), 64, 48).K[0, 0] == pytest.approx(32.0)


def test_flat_ground_depth_is_exact_and_sky_is_invalid():
    pitch = 10.0
    camera = CameraConfig(width_px=48, height_px=40, hfov_deg=80.0, pitch_deg=pitch, max_depth_m=60.0)
    world = _bare_world(0.0, camera)
    renderer = _renderer(world)
    rgb, depth = renderer.render(np.array([150.0, 150.0, 0.7]))
    assert rgb.shape == (40, 48, 3) and rgb.dtype == np.uint8
    assert depth.shape == (40, 48) and depth.dtype == np.float32
    K = renderer.camera.K
    y_n = (np.arange(40) - K[1, 2]) / K[1, 1]
    p = np.radians(pitch)
    down = y_n * np.cos(p) + np.sin(p)  # downward component of the ray per unit z-depth
    expected = np.where(down > 0, 1.5 / np.maximum(down, 1e-9), 0.0)
    expected = np.where(expected <= 60.0, expected, 0.0)
    for col in (0, 23, 47):
        np.testing.assert_allclose(depth[:, col], expected, rtol=2e-3, atol=1e-3)
    assert np.all(depth[: int(np.argmax(expected > 0))] == 0)  # sky and beyond-range terrain


def test_depth_lands_on_the_terrain_surface():
    camera = CameraConfig(width_px=64, height_px=48, pitch_deg=10.0, max_depth_m=60.0)
    world = _bare_world(3.0, camera, seed=2)
    renderer = _renderer(world)
    pose = np.array([140.0, 160.0, -2.0])
    _, depth = renderer.render(pose)
    valid = depth > 0
    assert valid.mean() > 0.3
    K = renderer.camera.K
    v, u = np.nonzero(valid)
    z = depth[valid].astype(np.float64)
    pts_cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    T = renderer.camera_pose(pose)
    pts = pts_cam @ T[:3, :3].T + T[:3, 3]
    ground = world.terrain.height(pts[:, 0], pts[:, 1])
    np.testing.assert_allclose(pts[:, 2], ground, atol=0.03)


def test_robot_follows_the_terrain_slope():
    world = _bare_world(3.0, CameraConfig(width_px=16, height_px=16), seed=1)
    pose = np.array([100.0, 120.0, 0.3])
    T = robot_attitude(world, pose)
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    assert T[2, 3] == pytest.approx(float(world.terrain.height(np.array(100.0), np.array(120.0))), abs=1e-5)
    gx, gy = world.terrain.gradient(np.array(100.0), np.array(120.0), step_m=1.0)
    slope_forward = np.cos(0.3) * float(gx) + np.sin(0.3) * float(gy)
    assert T[2, 0] / np.hypot(T[0, 0], T[1, 0]) == pytest.approx(slope_forward, rel=1e-6)
    assert np.arctan2(T[1, 0], T[0, 0]) == pytest.approx(0.3)  # heading unchanged by the tilt


def test_objects_occlude_with_exact_depth():
    camera = CameraConfig(width_px=33, height_px=33, hfov_deg=60.0, pitch_deg=0.0, forward_m=0.0, max_depth_m=60.0)
    world = _bare_world(0.0, camera)
    pose = np.array([150.0, 150.0, 0.0])
    # A round rock 10 m ahead at camera height: the central pixel sees its front at z = 9 m.
    rock = _one_object(world, (160.0, 150.0, 1.5), (1.0, 1.0, 1.0), KIND_ROCK)
    renderer = _renderer(dataclasses.replace(world, objects=rock))
    rgb_rock, depth = renderer.render(pose)
    assert depth[16, 16] == pytest.approx(9.0, abs=1e-3)
    assert depth[16, 0] == 0.0  # beside it: sky
    # A tree 12 m ahead: its trunk (r = 0.3 m) is hit at z = 11.7 m below the crown.
    tree = _one_object(world, (162.0, 150.0, 10.0), (3.0, 3.0, 4.0), KIND_CROWN, trunk=((162.0, 150.0, 0.0), 0.3, 10.0))
    renderer = _renderer(dataclasses.replace(world, objects=tree))
    _, depth = renderer.render(pose)
    assert depth[16, 16] == pytest.approx(11.7, abs=1e-3)
    assert depth[0, 16] > 0  # the crown fills the top of the image
    assert depth[0, 16] < 12.0
    # Without objects the centre is sky; the objects' pixels are not sky coloured.
    bare = _renderer(world)
    rgb_bare, depth_bare = bare.render(pose)
    assert depth_bare[16, 16] == 0.0
    assert np.abs(rgb_bare[16, 16].astype(int) - rgb_rock[16, 16].astype(int)).sum() > 60


def test_frames_look_like_a_ground_view_and_are_deterministic():
    assets = build_assets(preset("small"), 0)
    renderer = assets.renderer(Camera.of(preset("small").camera, 64, 48))
    pose = np.array([*assets.world.trails.polylines[0][20], 0.0])
    a_rgb, a_depth = renderer.render(pose, np.random.default_rng(3))
    b_rgb, b_depth = renderer.render(pose, np.random.default_rng(3))
    np.testing.assert_array_equal(a_rgb, b_rgb)
    np.testing.assert_array_equal(a_depth, b_depth)
    c_rgb, _ = renderer.render(pose, np.random.default_rng(4))
    assert not np.array_equal(a_rgb, c_rgb)  # sensor noise
    # Sky above (blue-ish, no depth), ground below (not blue, valid depth, nearer at the bottom).
    top, bottom = a_rgb[:3].reshape(-1, 3).astype(int), a_rgb[-3:].reshape(-1, 3).astype(int)
    assert bottom[:, 2].mean() < bottom[:, 0].mean()  # soil/grass: more red than blue
    assert np.all(a_depth[-1] > 0) and a_depth[-1].mean() < a_depth[-12].mean() < 60.0
    assert (a_depth[0] == 0).mean() > 0.3 and top[a_depth[:3].reshape(-1) == 0][:, 2].mean() > top[:, 0].mean() - 40


def test_renderer_rejects_a_mismatched_shadow_raster():
    world = _bare_world(0.0, CameraConfig(width_px=16, height_px=16))
    with pytest.raises(ValueError, match="ground_lit has shape"):
        GroundRenderer(world, make_textures(0), np.ones((3, 3), np.float32))


def test_shadows_fall_away_from_the_sun():
    grid = Grid.covering((60.0, 60.0), 0.3)
    top = np.zeros(grid.shape, np.float32)
    bottom = np.full(grid.shape, np.inf, np.float32)
    r, c = grid.height_px // 2, grid.width_px // 2
    top[r - 5 : r + 5, c - 5 : c + 5] = 10.0  # a 3 m box, 10 m tall
    bottom[r - 5 : r + 5, c - 5 : c + 5] = 0.0
    sun = Sun.of(AppearanceConfig(sun_azimuth_deg=0.0, sun_elevation_deg=45.0))  # sun in the east
    lit = cast_shadows(top, bottom, None, grid, sun, factor=1)
    # The shadow lies west of the box, about 10 m long (tan 45° = 1), and none lies east.
    west = lit[r, c - 5 - int(8.0 / 0.3) : c - 5]
    east = lit[r, c + 6 : c + 6 + int(8.0 / 0.3)]
    assert west.mean() < 0.2 and east.min() > 0.95
    assert lit[r, c - 5 - int(12.0 / 0.3)] > 0.95  # it ends


def test_orthophoto_crowns_hide_the_trails_and_seasons_differ():
    config = preset("small")
    world = make_world(config, 0)
    tex = make_textures(0)
    view = splat_objects(world, tex)
    ortho = render_orthophoto(world, tex, view)
    assert ortho.image.shape == (1000, 1000, 3) and ortho.image.dtype == np.uint8
    assert ortho.canopy.any()
    on_trail = world.cover.trail_dist < world.cover.trail_half_width
    hidden = ortho.canopy & on_trail
    open_trail = ~ortho.canopy & on_trail
    # Under a crown the pixel shows the crown (green-dark), not the light trail.
    assert ortho.image[hidden].mean() < ortho.image[open_trail].mean() - 20
    autumn = dataclasses.replace(world, config=config.model_copy(update={"aerial": AppearanceConfig(season="autumn")}))
    ortho_autumn = render_orthophoto(autumn, tex, view)
    crown_colour = ortho.image[ortho.canopy].mean(axis=0)
    autumn_colour = ortho_autumn.image[ortho.canopy].mean(axis=0)
    assert autumn_colour[0] > crown_colour[0] + 15  # autumn foliage is redder


def test_bench_reports_frames_per_second():
    result = benchmark_render("small", seed=0, size_px=32, frames=3)
    assert result.frames == 3 and result.fps > 0 and "frames/s" in str(result)
    with pytest.raises(ValueError, match="size_px"):
        benchmark_render("small", size_px=4)


def test_single_threaded_restores_the_thread_count():
    import torch

    before = torch.get_num_threads()
    with single_threaded():
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
