"""Console panels: pure image functions on real tensors of the tiny network, and `render_panel` on a session."""

from __future__ import annotations

import copy
import dataclasses
import math

import cv2
import numpy as np
import pytest
import torch

from app.console import panels as P
from app.console.commands import Initialise, StepForward
from bevpf_core.geo.geomap import GeoMap
from bevpf_core.localization.feature_cache import AerialFeatureCache
from bevpf_core.networks.model import seeded_model

TIMEOUT_S = 60.0
RES = 0.3


@pytest.fixture(scope="module")
def net(tiny_model_config):
    return seeded_model(tiny_model_config())


@pytest.fixture(scope="module")
def geomap():
    """A 300 × 300 px (90 m) map of smooth random texture, its west column band invalid."""
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 256, (300, 300, 3), dtype=np.uint8), (0, 0), 3)
    valid = np.ones((300, 300), dtype=bool)
    valid[:, :20] = False
    return GeoMap(image, valid, epsg=32617, west_utm=600_000.0, north_utm=4_480_000.0, res_m_per_px=RES)


@pytest.fixture(scope="module")
def bev(net):
    """The BEV of a synthetic frame: random RGB, flat ground 2–12 m ahead (depth registered to the image)."""
    s = net.config.ground_image_px
    rng = np.random.default_rng(1)
    rgb = torch.from_numpy(rng.random((1, 3, s, s), dtype=np.float32))
    rows = torch.arange(s, dtype=torch.float32)[:, None].expand(s, s)
    depth = torch.where(rows > s / 2, 2.0 + 10.0 * (s - rows) / (s / 2), torch.zeros(()))[None]  # sky invalid
    K = torch.tensor([[[s / 2, 0.0, s / 2], [0.0, s / 2, s / 2], [0.0, 0.0, 1.0]]])
    T = torch.eye(4)[None]
    T[0, :3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # optical → robot
    T[0, 2, 3] = 1.0
    with torch.inference_mode():
        return net.encode_ground(rgb, depth, K, T, res_m_per_px=RES)


@pytest.fixture(scope="module")
def aerial(net, geomap):
    return AerialFeatureCache(net, geomap).compute(np.array([0.0, 0.0]))


def _turbo(t: float) -> np.ndarray:
    return P._colormap(np.array([[t]]), cv2.COLORMAP_TURBO)[0, 0]


def test_depth_panel_blacks_out_invalid_pixels_and_maps_near_to_warm():
    depth = np.full((48, 64), 10.0, dtype=np.float32)
    depth[:, :16] = 0.0  # invalid
    depth[:, 16:32] = np.nan  # invalid
    depth[:, 48:] = 1.0  # near
    image = P.depth_panel(depth, max_depth_m=10.0)
    scale = P.PANEL_SIDE_PX / 64
    body = image[: round(48 * scale)]
    assert image.shape[1] == P.PANEL_SIDE_PX and image.shape[0] == body.shape[0] + 36
    col = lambda c: int((c + 0.5) * scale)  # noqa: E731  (centre of a source column)
    assert (body[:, col(2)] == 0).all() and (body[:, col(20)] == 0).all()
    np.testing.assert_array_equal(body[10, col(40)], _turbo(0.0))  # 10 m = the far end: blue
    np.testing.assert_array_equal(body[10, col(60)], _turbo(0.9))  # 1 m of 10 m: near the warm end
    with pytest.raises(ValueError, match="depth_m"):
        P.depth_panel(np.zeros((2, 3, 4)))


def test_rgb_panel_keeps_the_aspect_and_rejects_other_images():
    rgb = np.zeros((120, 160, 3), dtype=np.uint8)
    rgb[:, 80:] = (200, 40, 10)
    image = P.rgb_panel(rgb)
    assert image.shape == (216 + 22, P.PANEL_SIDE_PX, 3)
    np.testing.assert_array_equal(image[100, P.PANEL_SIDE_PX - 5], (200, 40, 10))
    with pytest.raises(ValueError, match="uint8"):
        P.rgb_panel(rgb.astype(np.float32))


def test_distinctiveness_panel_shows_sigmoid_c_on_valid_cells_and_grey_elsewhere(bev):
    valid = bev.valid[0, 0].numpy()
    assert valid.any() and not valid.all()
    image = P.distinctiveness_panel(bev)
    h_b = valid.shape[0]
    factor = image.shape[1] // h_b
    assert factor * h_b == image.shape[1] and image.shape[0] == image.shape[1] + 36
    c = torch.sigmoid(bev.C_logits[0, 0]).numpy()
    rows, cols = np.nonzero(valid)
    for r, q in list(zip(rows, cols))[:: max(1, len(rows) // 20)]:
        if r >= h_b - 3:
            continue  # the robot marker covers the bottom rows
        expected = P._colormap(c[r : r + 1, q : q + 1], cv2.COLORMAP_VIRIDIS)[0, 0]
        np.testing.assert_array_equal(image[r * factor + factor // 2, q * factor + factor // 2], expected)
    r, q = np.argwhere(~valid)[0]
    np.testing.assert_array_equal(image[r * factor, q * factor], P._INVALID_GREY)


def test_feature_basis_is_deterministic_orthonormal_and_scale_invariant(aerial):
    basis = P.feature_basis(aerial.F)
    again = P.feature_basis(aerial.F.clone())
    np.testing.assert_array_equal(basis.components, again.components)
    np.testing.assert_allclose(basis.components @ basis.components.T, np.eye(3), atol=1e-5)
    rgb = P.features_to_rgb(aerial.F[0], basis)
    assert rgb.shape == (*aerial.F.shape[-2:], 3)
    # The 2–98 % stretch uses the whole range on the features it was fitted on.
    assert all(rgb[..., k].min() == 0 and rgb[..., k].max() == 255 for k in range(3))
    # Colours depend on feature directions only (the score is a cosine).
    np.testing.assert_array_equal(P.features_to_rgb(3.0 * aerial.F[0], basis), rgb)


def test_bev_features_use_the_aerial_basis_and_grey_invalid_cells(bev, aerial):
    basis = P.feature_basis(aerial.F)
    image = P.bev_features_panel(bev, basis)
    valid = bev.valid[0, 0].numpy()
    factor = image.shape[1] // valid.shape[0]
    expected = P.features_to_rgb(bev.G[0], basis)
    r, q = np.argwhere(valid[:-3])[0]
    np.testing.assert_array_equal(image[r * factor, q * factor], expected[r, q])
    r, q = np.argwhere(~valid)[0]
    np.testing.assert_array_equal(image[r * factor, q * factor], P._INVALID_GREY)


def test_weight_colors_span_three_decades():
    log_w = np.array([0.0, math.log(1e-3), math.log(1e-6), -math.inf, math.log(10**-1.5)])  # -inf: a zero weight
    colors = P.weight_colors(log_w - 5.0)  # any normalisation
    low, high = P.weight_ramp(np.array([0.0, 1.0]))
    np.testing.assert_array_equal(colors[0], high)
    for k in (1, 2, 3):
        np.testing.assert_array_equal(colors[k], low)
    np.testing.assert_array_equal(colors[4], P.weight_ramp(np.array(0.5)))
    assert high[0] > 200 and low[2] > 200  # orange-red heavy, blue light: both bright on aerial imagery


def test_aerial_panel_draws_particles_and_the_estimate_where_they_are(aerial):
    basis = P.feature_basis(aerial.F)
    center = aerial.center_local_xy
    particle = np.array([[center[0] + 12.0, center[1] - 6.0, 0.0]])  # 12 m east, 6 m south of the centre
    image = P.aerial_features_panel(aerial, basis, particle, np.zeros(1), np.array([*center, 0.0]), None)
    side = image.shape[1]
    assert image.shape[0] == side + 36
    metres_per_px = aerial.crop.size_px * aerial.crop.res_m_per_px / side
    x, y = side / 2 + 12.0 / metres_per_px, side / 2 + 6.0 / metres_per_px  # north-up: south is down
    np.testing.assert_array_equal(image[round(y - 0.5), round(x - 0.5)], P.weight_ramp(np.array(1.0)))
    np.testing.assert_array_equal(image[side // 2, side // 2], P._ESTIMATE_COLOR)


def test_likelihood_grid_is_north_up_and_scores_as_the_filter_does(net, bev, aerial):
    grid = P.likelihood_grid(net, bev, aerial, 0.7, side=6)
    assert grid.scores.shape == (6, 6) and grid.xy_local.shape == (6, 6, 2)
    crop_m = aerial.crop.size_px * aerial.crop.res_m_per_px
    assert grid.spacing_m == pytest.approx(crop_m / 6)
    assert grid.xy_local[0, 0, 1] > grid.xy_local[-1, 0, 1] and grid.xy_local[0, -1, 0] > grid.xy_local[0, 0, 0]
    for i, j in ((0, 0), (1, 4), (5, 2)):
        pose = torch.tensor([[*grid.xy_local[i, j], 0.7]], dtype=torch.float32)
        with torch.inference_mode():
            single = float(net.score(bev, aerial.F, pose, aerial.T_local_feat)[0])
        assert grid.scores[i, j] == pytest.approx(single, abs=1e-5)


def test_likelihood_grid_side_bounds_the_work():
    for cells, dim in ((2745, 16), (15000, 32), (300, 8), (1, 1)):
        side = P.likelihood_grid_side(cells, dim)
        assert 4 <= side <= 32
        assert side == 4 or side**2 * cells * dim <= P.LIKELIHOOD_WORK_BUDGET
        assert side == 32 or (side + 1) ** 2 * cells * dim > P.LIKELIHOOD_WORK_BUDGET
    assert P.likelihood_grid_side(2745, 16) == 16  # the lite model's measured case: 256 poses


def test_likelihood_panel_peaks_at_the_best_score_and_marks_the_truth(aerial):
    side = 8
    scores = np.zeros((side, side), dtype=np.float32)
    scores[2, 5] = 0.3
    xy = np.zeros((side, side, 2))
    grid = P.LikelihoodGrid(scores=scores, xy_local=xy, yaw_rad=0.0, spacing_m=1.0)
    gt = np.array([*aerial.center_local_xy, math.pi / 2])
    image = P.likelihood_panel(grid, aerial, None, gt, tau_s=0.01)  # exp(−30) off the peak: the colormap floor
    body = image[: P.PANEL_SIDE_PX]
    cell = P.PANEL_SIDE_PX / side
    brightest = np.unravel_index(body.astype(int).sum(axis=-1).argmax(), body.shape[:2])  # inferno: monotonic
    assert (int(brightest[0] // cell), int(brightest[1] // cell)) == (2, 5)
    np.testing.assert_array_equal(body[2, 2], P._colormap(np.array([[0.0]]), cv2.COLORMAP_INFERNO)[0, 0])
    ring = body[P.PANEL_SIDE_PX // 2, P.PANEL_SIDE_PX // 2 + 6]  # the ground-truth ring, 6 px from its centre
    assert ring[1] > 150 and ring[0] < 120


def test_likelihood_panel_shows_each_grid_cell_flat(aerial):
    side = 6
    scores = np.random.default_rng(0).uniform(0.0, 0.2, (side, side)).astype(np.float32)
    grid = P.LikelihoodGrid(scores=scores, xy_local=np.zeros((side, side, 2)), yaw_rad=0.0, spacing_m=1.0)
    body = P.likelihood_panel(grid, aerial, None, None, tau_s=0.1)[: P.PANEL_SIDE_PX]
    cell = P.PANEL_SIDE_PX // side
    blocks = body.reshape(side, cell, side, cell, 3)
    assert (blocks == blocks[:, :1, :, :1]).all()  # one colour per cell: no interpolation between samples
    relative = np.exp((scores.astype(np.float64) - scores.max()) / 0.1)
    np.testing.assert_array_equal(blocks[:, 0, :, 0], P._colormap(relative, cv2.COLORMAP_INFERNO))  # … its sample's


def test_render_panel_on_a_session(make_session):
    def decoded(name, snapshot):
        image = cv2.imdecode(np.frombuffer(P.render_panel(name, snapshot, session), np.uint8), cv2.IMREAD_COLOR)
        assert image is not None and image.shape[1] == P.PANEL_SIDE_PX
        return image[..., ::-1]

    def background_share(image):
        return float((image == P._BACKGROUND).all(axis=-1).mean())

    session = make_session()
    idle = session.snapshot()
    for name in P.PANEL_NAMES:  # before initialisation: the camera images, messages for the rest
        share = background_share(decoded(name, idle))
        assert share < 0.5 if name in ("rgb", "depth") else share > 0.9, name
    gt = idle.frame.gt_pose_utm
    session.submit(Initialise(tuple(float(v) for v in gt))).result(TIMEOUT_S)
    snapshot = session.submit(StepForward()).result(TIMEOUT_S)
    for name in P.PANEL_NAMES:
        image = decoded(name, snapshot)
        assert image.shape[0] > 200 and background_share(image) < 0.5, name  # a picture above its legend
    with pytest.raises(ValueError, match="unknown panel"):
        P.render_panel("nope", snapshot, session)


def test_panels_of_device_tensors_match_the_cpu(net, bev, aerial, device):
    """The panels read tensors from the model's device (CUDA where present) and draw the same images."""
    net_d = copy.deepcopy(net).to(device)
    bev_d = dataclasses.replace(bev, **{f.name: getattr(bev, f.name).to(device) for f in dataclasses.fields(bev)})
    aerial_d = dataclasses.replace(aerial, F=aerial.F.to(device), T_local_feat=aerial.T_local_feat.to(device))
    basis = P.feature_basis(aerial.F)
    basis_d = P.feature_basis(aerial_d.F)
    np.testing.assert_allclose(basis_d.components, basis.components, atol=1e-4)
    np.testing.assert_array_equal(P.distinctiveness_panel(bev_d), P.distinctiveness_panel(bev))
    rgb, rgb_d = P.features_to_rgb(bev.G[0], basis), P.features_to_rgb(bev_d.G[0], basis)
    assert np.abs(rgb.astype(int) - rgb_d).max() <= 1  # float rounding on another device
    grid, grid_d = P.likelihood_grid(net, bev, aerial, 0.3, side=5), P.likelihood_grid(net_d, bev_d, aerial_d, 0.3, side=5)
    np.testing.assert_allclose(grid_d.scores, grid.scores, atol=1e-4)
