"""ONNX export of `BevPatchNet` as five sub-graphs, for deployment runtimes (onnxruntime; no float64
anywhere, so TensorRT is not ruled out, though it is untested).

The network is cut where the filter caches or re-uses tensors, so each graph runs at its own rate:

    ground_encoder.onnx   rgb → features                                             (every frame)
    bev_mapper.onnx       features, depth_m, K, T_robot_camera, res_m_per_px → bev, valid
    bev_encoder.onnx      bev, valid → G, C_logits, log_sigma2
    aerial_encoder.onnx   crop_rgb → F_aerial                                        (when the crop moves)
    patch_scoring.onnx    G, C_logits, valid, F_aerial, poses_local (N, 3), T_local_feat, res_m_per_px
                          → scores (N,)                                              (N is a dynamic axis)

plus `bevpf_onnx.json`, which lists every input and output (name, shape, dtype, units), the model config
and where the weights came from. Every graph has batch size 1 (one frame, one crop: what the filter
feeds) and the image, depth, crop and BEV sizes of the config; only the particle count N is dynamic.

Graphs are traced by torch.onnx's `torch.export`-based exporter (it needs `onnxscript`), at opset 21 by
default (any ≥ 18; see `DEFAULT_OPSET`). The TorchScript exporter (`dynamo=False`) is not used: it cannot
export the adaptive average pooling of UPerNet's pyramid pooling, and its BEV mapper graph differed from
PyTorch by 1.4. Three parts do not export as written (or not reliably), so the graphs use wrappers that
compute the same function (`onnx_graph_modules`; the tests hold them equal to `BevPatchNet`):

- the patch scoring picks the valid cells with a host-side count and scores particles in chunks sized
  to a memory budget (a Python loop over N); the scoring graph selects them with `NonZero` (a dynamic
  cell count V) and scores all N particles at once, holding (D, N, V) sampled features;
- `torch.linalg.inv` of `T_local_feat` has no ONNX operator, and the float64 composition of the sampling
  affine has no TensorRT one: the graph inverts the affine in closed form and composes it in float32,
  ordered so that it loses no precision (large map-local values are only subtracted, never multiplied);
- the lift-splat's per-cell max (`scatter_reduce(..., "amax")`) becomes `ScatterElements(reduction="max")`,
  which is why the opset is at least 18, and its sums use `scatter_add` rather than `index_add`, whose
  `ScatterND` translation races on onnxruntime's CPU threads (`splat_softmax_scatter`); the rest of the
  lift-splat is `BevMapper.forward` itself, which takes the splat function as an argument.

Usage::

    net, _ = load_checkpoint("runs/lite/weights.pt")        # or seeded_model("lite") to try a runtime
    result = export_onnx(net, Path("exported/lite"))
    diffs = onnxruntime_parity(net, result.out_dir)          # max |ONNX − PyTorch| per output
    print(result.manifest_path, {name: g.export_s for name, g in result.graphs.items()})
"""

from __future__ import annotations

import copy
import importlib.util
import json
import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bevpf_core.networks.aerial_encoder import AERIAL_FEATURE_STRIDE
from bevpf_core.networks.bev_grid import bev_index_to_robot
from bevpf_core.networks.model import BevPatchNet
from bevpf_core.networks.patch_sampler import feature_transform
from bevpf_core.networks.scoring import ScoreNormalization

__all__ = [
    "DEFAULT_OPSET",
    "GRAPH_NAMES",
    "MANIFEST_NAME",
    "MIN_OPSET",
    "ExportResult",
    "GraphExport",
    "PatchScoringGraph",
    "TensorSpec",
    "export_onnx",
    "example_inputs",
    "graph_specs",
    "onnx_graph_modules",
    "onnxruntime_parity",
    "reference_values",
    "splat_softmax_scatter",
]

GRAPH_NAMES = ("ground_encoder", "bev_mapper", "bev_encoder", "aerial_encoder", "patch_scoring")
"""The exported sub-graphs, in pipeline order; each is written to `<name>.onnx`."""

MANIFEST_NAME = "bevpf_onnx.json"
"""The JSON file describing the exported graphs, written next to them."""

MANIFEST_FORMAT = 1
MIN_OPSET = 18
"""Oldest ONNX opset with `ScatterElements(reduction="max")`, which the BEV mapper needs."""

DEFAULT_OPSET = 21
"""Opset 21 has `GroupNormalization` (the exporter writes GroupNorm as one op); below it GroupNorm becomes
reshapes around `InstanceNormalization`, whose float32 statistics onnxruntime computes less accurately: on
the sparse BEV of the paper config the BEV encoder's G then differs from PyTorch by 1.7e-3 instead of 2e-4."""

_EPS = 1e-6  # as `bevpf_core.networks.scoring`
_SCORING_INPUTS = ("G", "C_logits", "valid", "F_aerial", "poses_local", "T_local_feat", "res_m_per_px")


@dataclass(frozen=True)
class TensorSpec:
    """One input or output of an exported graph.

    Attributes:
        name: the ONNX value name.
        shape: sizes; a string names a dynamic axis (only "N", the particle count).
        dtype: "float32" or "bool".
        description: meaning, units and frame.
    """

    name: str
    shape: tuple[int | str, ...]
    dtype: str
    description: str

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype, "description": self.description}


@dataclass(frozen=True)
class GraphExport:
    """One written graph.

    Attributes:
        name: one of `GRAPH_NAMES`.
        path: the `.onnx` file.
        inputs, outputs: their specs, in the graph's order.
        export_s: wall time of tracing, translating and writing it, seconds.
        size_bytes: size of the file.
    """

    name: str
    path: Path
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]
    export_s: float
    size_bytes: int


@dataclass(frozen=True)
class ExportResult:
    """What `export_onnx` wrote.

    Attributes:
        out_dir: the folder.
        graphs: by name, in `GRAPH_NAMES` order.
        manifest_path: the JSON description (`MANIFEST_NAME`).
        manifest: its content.
    """

    out_dir: Path
    graphs: dict[str, GraphExport]
    manifest_path: Path
    manifest: dict[str, Any]


# --------------------------------------------------------------------------------------------------
# The graphs as modules


class _GroundEncoderGraph(nn.Module):
    def __init__(self, model: BevPatchNet) -> None:
        super().__init__()
        self.encoder = model.ground_encoder

    def forward(self, rgb: Tensor) -> Tensor:
        return self.encoder(rgb)


def splat_softmax_scatter(values: Tensor, logits: Tensor, cell: Tensor, num_cells: int) -> tuple[Tensor, Tensor]:
    """`bevpf_core.networks.bev_mapper.splat_softmax` with every scatter a `scatter_reduce` / `scatter_add`.

    Same arguments, results and math; only the sums use `scatter_add` instead of `index_add`. The exporter
    writes `index_add` as `ScatterND(reduction="add")`, which onnxruntime's CPU kernel runs on several
    threads without guarding duplicate indices, so points of one cell race and the splatted BEV changes
    from run to run (microsoft/onnxruntime#18048, #23396; measured here: up to 0.18 on a real frame);
    `scatter_add` becomes `ScatterElements(reduction="add")`, which it runs sequentially.

    Args:
        values: (B, P, C) point features.
        logits: (B, P) point weight logits.
        cell: (B, P) int64 cell index in [0, num_cells), or -1 for points to drop.
        num_cells: cells per batch element.

    Returns:
        averaged: (B, num_cells, C) float32, empty cells 0; occupied: (B, num_cells) bool.
    """
    batch, points, channels = values.shape
    device = values.device
    offset = torch.arange(batch, device=device)[:, None] * num_cells
    flat = torch.where(cell >= 0, cell + offset, batch * num_cells).reshape(-1)  # spare slot for dropped points
    logits = logits.float().reshape(-1)
    slots = batch * num_cells + 1
    cell_max = torch.full((slots,), -torch.inf, device=device).scatter_reduce(
        0, flat, logits.detach(), reduce="amax", include_self=True
    )
    weights = torch.exp(logits - cell_max[flat])  # (B·P,) in (0, 1]
    denom = torch.zeros(slots, device=device).scatter_add(0, flat, weights)
    numer = torch.zeros(slots, channels, device=device).scatter_add(
        0, flat[:, None].expand(-1, channels), weights[:, None] * values.float().reshape(-1, channels)
    )
    occupied = denom[:-1] > 0
    averaged = numer[:-1] / denom[:-1].clamp_min(1.0)[:, None]
    return averaged.reshape(batch, num_cells, channels), occupied.reshape(batch, num_cells)


class _BevMapperGraph(nn.Module):
    """`BevMapper.forward` itself, with the image size fixed at export and the splat of `splat_softmax_scatter`."""

    def __init__(self, model: BevPatchNet, image_hw: tuple[int, int]) -> None:
        super().__init__()
        self.mapper = model.bev_mapper
        self.image_hw = tuple(image_hw)

    def forward(
        self, features: Tensor, depth_m: Tensor, K: Tensor, T_robot_camera: Tensor, res_m_per_px: Tensor
    ) -> tuple[Tensor, Tensor]:
        return self.mapper(
            features, depth_m, K, T_robot_camera, res_m_per_px, self.image_hw, splat=splat_softmax_scatter
        )


class _BevEncoderGraph(nn.Module):
    def __init__(self, model: BevPatchNet) -> None:
        super().__init__()
        self.encoder = model.bev_encoder

    def forward(self, bev: Tensor, valid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        return self.encoder(bev, valid)


class _AerialEncoderGraph(nn.Module):
    def __init__(self, model: BevPatchNet) -> None:
        super().__init__()
        self.encoder = model.aerial_encoder

    def forward(self, crop_rgb: Tensor) -> Tensor:
        return self.encoder(crop_rgb)


def _inverse_2x2(A: Tensor) -> Tensor:
    """(2, 2) → its inverse, in closed form (ONNX has no matrix inverse)."""
    det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    return torch.stack([torch.stack([A[1, 1], -A[0, 1]]), torch.stack([-A[1, 0], A[0, 0]])]) / det


class PatchScoringGraph(nn.Module):
    """`score_poses` for one frame in an export-friendly form: valid cells by `nonzero`, no chunking.

    The same function as `bevpf_core.networks.scoring.score_poses` with B = 1 (and `BevPatchNet.score`
    with (N, 3) poses): the cells that can count (the valid ones under "valid_cells", all under
    "grid_cells") are gathered, every particle's affine sampling grid is composed (in float32, see
    the module docstring) and applied to them, F is read by bilinear `grid_sample` with zero padding, and the
    distinctiveness-weighted cosines are summed and normalised. One zero-weight padding cell keeps the
    cell axis non-empty when a frame has no valid cell (its score is then 0, as in `score_poses`).
    All N particles are sampled at once: peak memory ≈ N · V · (2·D + 8) · 4 bytes for V scored cells.

    Args:
        bev_hw: (H_b, W_b) of the BEV grid.
        normalization: as `score_poses`.

    Forward:
        G: (1, D, H_b, W_b) BEV features (any scale; normalised here).
        C_logits: (1, 1, H_b, W_b) distinctiveness logits.
        valid: (1, 1, H_b, W_b) bool, BEV cells with at least one lifted point.
        F_aerial: (1, D, H_a, W_a) aerial features.
        poses_local: (N, 3) float32 poses (x, y, θ) in map-local metres / radians.
        T_local_feat: (3, 3) float32 feature pixel (col, row) → map-local metres affine.
        res_m_per_px: (1,) BEV cell size in metres.
        returns: (N,) scores in [−1, 1].

    Convention: as `bevpf_core.networks.patch_sampler` (pose frame, BEV anchor, `T_local_feat`).
    """

    def __init__(self, bev_hw: tuple[int, int], normalization: ScoreNormalization) -> None:
        super().__init__()
        if normalization not in ("valid_cells", "grid_cells"):
            raise ValueError(f"normalization must be 'valid_cells' or 'grid_cells', got {normalization!r}")
        self.bev_hw = tuple(bev_hw)
        self.normalization = normalization

    def forward(
        self,
        G: Tensor,
        C_logits: Tensor,
        valid: Tensor,
        F_aerial: Tensor,
        poses_local: Tensor,
        T_local_feat: Tensor,
        res_m_per_px: Tensor,
    ) -> Tensor:
        bev_h, bev_w = self.bev_hw
        feat_h, feat_w = F_aerial.shape[-2:]
        channels = G.shape[1]
        flat_valid = valid.reshape(-1)
        if self.normalization == "valid_cells":
            index = torch.nonzero(flat_valid).reshape(-1)  # (V,) valid cells, row-major as `score_poses`
            real = torch.ones_like(index, dtype=torch.float32)
        else:
            index = torch.arange(bev_h * bev_w, device=G.device)
            real = torch.ones(bev_h * bev_w, device=G.device)
        # One zero-weight padding cell: V ≥ 1 even for a frame without valid cells.
        index = torch.cat([index, index.new_zeros(1)])
        real = torch.cat([real, real.new_zeros(1)])
        denom = real.sum().clamp_min(1.0)  # valid cells (or H_b·W_b); 1 for a frame without any
        G_cells = F.normalize(G, dim=1, eps=_EPS).reshape(channels, -1)[:, index]  # (D, V)
        weight = torch.sigmoid(C_logits.reshape(-1))[index] * real  # (V,)
        cells = torch.stack([index % bev_w, index // bev_w], dim=-1).to(torch.float32)  # (V, 2) as (col, row)
        # The affine chain cell → robot → local → feature pixel → normalised, in float32 (TensorRT has no
        # float64), ordered so that no large map-local value is multiplied: the pose enters only through
        # its offset from the feature map's origin, one subtraction of two nearby numbers.
        T_robot_bev = bev_index_to_robot(bev_h, bev_w, res_m_per_px.reshape(()).to(torch.float32))  # (3, 3)
        xy_robot = cells @ T_robot_bev[:2, :2].T + T_robot_bev[:2, 2]  # (V, 2) metres (x forward, y left)
        T = T_local_feat.to(torch.float32)
        A_inv = _inverse_2x2(T[:2, :2])  # map-local metres → feature pixels (without the origin)
        to_norm = torch.tensor([2.0 / feat_w, 2.0 / feat_h], device=G.device)  # feature pixels → [−1, 1]
        cos, sin = torch.cos(poses_local[:, 2]), torch.sin(poses_local[:, 2])
        R_local_robot = torch.stack([torch.stack([cos, -sin], dim=-1), torch.stack([sin, cos], dim=-1)], dim=-2)
        M = (to_norm[:, None] * A_inv) @ R_local_robot  # (N, 2, 2): robot metres → normalised offset
        offset = ((poses_local[:, :2] - T[:2, 2]) @ A_inv.T) * to_norm - 1.0  # (N, 2): the robot's position
        grid = xy_robot @ M.transpose(1, 2) + offset[:, None]  # (N, V, 2) as (g_x, g_y)
        samples = F.grid_sample(
            F_aerial, grid[None], mode="bilinear", padding_mode="zeros", align_corners=False
        )  # (1, D, N, V)
        dot = (samples * G_cells[None, :, None]).sum(dim=1)  # (1, N, V)
        norm = (samples * samples).sum(dim=1).clamp_min(_EPS**2).sqrt()
        return ((dot / norm) * weight).sum(dim=2)[0] / denom


def onnx_graph_modules(model: BevPatchNet) -> dict[str, nn.Module]:
    """The module each sub-graph is traced from, by name (`GRAPH_NAMES`); they share `model`'s weights.

    Chained, they compute `BevPatchNet.encode_ground` / `encode_aerial` / `score` for one frame:
    `bev_mapper(ground_encoder(rgb), depth_m, K, T_robot_camera, res)` → `(bev, valid)`,
    `bev_encoder(bev, valid)` → `(G, C_logits, log_sigma2)`, and
    `patch_scoring(G, C_logits, valid, aerial_encoder(crop), poses (N, 3), T_local_feat, res)` → `(N,)`.

    The ground image (and so K) is the config's `ground_image_px` square.

    Args:
        model: the network (put it in eval mode first for deterministic outputs).
    """
    side = model.config.ground_image_px
    modules: dict[str, nn.Module] = {
        "ground_encoder": _GroundEncoderGraph(model),
        "bev_mapper": _BevMapperGraph(model, (side, side)),
        "bev_encoder": _BevEncoderGraph(model),
        "aerial_encoder": _AerialEncoderGraph(model),
        "patch_scoring": PatchScoringGraph(model.bev_hw, model.config.score_normalization),
    }
    for module in modules.values():
        module.train(model.training)  # a new wrapper starts in training mode; keep the model's mode
    return modules


def graph_specs(
    model: BevPatchNet, *, depth_hw: tuple[int, int] | None = None
) -> dict[str, tuple[tuple[TensorSpec, ...], tuple[TensorSpec, ...]]]:
    """The (inputs, outputs) of each exported graph for `model`'s config, by name.

    Args:
        model: the network.
        depth_hw: (H_d, W_d) of the depth input; default the ground image size.
    """
    c = model.config
    side, stride = c.ground_image_px, c.ground_feature_stride
    feat, hidden, dim, cells = side // stride, c.ground_hidden_dim, c.feature_dim, c.bev_cells
    crop, aerial = c.aerial_crop_px, c.aerial_crop_px // AERIAL_FEATURE_STRIDE
    depth_h, depth_w = depth_hw or (side, side)
    bev_note = (
        "BEV grid: row 0 farthest ahead, robot at the bottom-centre cell (H_b − 1, W_b // 2), "
        "columns to the robot's right"
    )
    res = TensorSpec("res_m_per_px", (1,), "float32", "metres per BEV cell (the aerial map's resolution)")
    valid = TensorSpec("valid", (1, 1, cells, cells), "bool", f"BEV cells with at least one lifted point; {bev_note}")
    G = TensorSpec("G", (1, dim, cells, cells), "float32", f"BEV matching features (unnormalised); {bev_note}")
    C = TensorSpec("C_logits", (1, 1, cells, cells), "float32", "distinctiveness logits (distinctiveness = sigmoid)")
    F_aerial = TensorSpec(
        "F_aerial",
        (1, dim, aerial, aerial),
        "float32",
        "aerial features, north-up; feature pixel (c, r) covers crop pixels [4c, 4c + 4) × [4r, 4r + 4)",
    )
    features = TensorSpec(
        "features", (1, hidden, feat, feat), "float32", f"ground features at 1/{stride} of the image"
    )
    bev = TensorSpec(
        "bev", (1, hidden, cells, cells), "float32", f"splatted ground features, empty cells 0; {bev_note}"
    )
    return {
        "ground_encoder": (
            (TensorSpec("rgb", (1, 3, side, side), "float32", "onboard RGB in [0, 1], channels R, G, B"),),
            (features,),
        ),
        "bev_mapper": (
            (
                features,
                TensorSpec(
                    "depth_m",
                    (1, depth_h, depth_w),
                    "float32",
                    "z-depth in metres registered to the RGB image (same field of view); 0 or NaN = invalid",
                ),
                TensorSpec(
                    "K", (1, 3, 3), "float32", f"intrinsics of the {side}×{side} RGB image (pixel centres at integers)"
                ),
                TensorSpec(
                    "T_robot_camera",
                    (1, 4, 4),
                    "float32",
                    "camera optical (z forward, x right, y down) → robot (x forward, y left, z up), metres",
                ),
                res,
            ),
            (bev, valid),
        ),
        "bev_encoder": (
            (bev, valid),
            (G, C, TensorSpec("log_sigma2", (1,), "float32", "frame-level uncertainty log σ²")),
        ),
        "aerial_encoder": (
            (TensorSpec("crop_rgb", (1, 3, crop, crop), "float32", "north-up aerial crop RGB in [0, 1]"),),
            (F_aerial,),
        ),
        "patch_scoring": (
            (
                G,
                C,
                valid,
                F_aerial,
                TensorSpec(
                    "poses_local",
                    ("N", 3),
                    "float32",
                    "particle poses (x east, y north, θ counter-clockwise from east) in map-local metres / radians",
                ),
                TensorSpec(
                    "T_local_feat",
                    (3, 3),
                    "float32",
                    "affine: feature pixel (col, row), pixel centres at +0.5 → map-local metres "
                    "(the crop's T_local_crop · diag(4, 4, 1))",
                ),
                res,
            ),
            (
                TensorSpec(
                    "scores",
                    ("N",),
                    "float32",
                    f"matching score of each pose in [−1, 1] (normalisation '{c.score_normalization}')",
                ),
            ),
        ),
    }


# --------------------------------------------------------------------------------------------------
# Example inputs and the PyTorch reference of every graph value


def example_inputs(
    model: BevPatchNet,
    *,
    depth_hw: tuple[int, int] | None = None,
    num_particles: int = 16,
    res_m_per_px: float = 0.3,
    generator: torch.Generator | None = None,
) -> dict[str, Tensor]:
    """Synthetic inputs of the whole pipeline, by graph input name, for tracing and parity checks.

    Random RGB images; the depth of flat ground seen by a camera 1.5 m above the robot origin, looking
    ahead and pitched 10° down (sky = 0, invalid); a north-up crop centred on the map-local origin;
    particles within ±10 m of it with any heading.

    Args:
        model: the network (its config gives the sizes).
        depth_hw: (H_d, W_d) of `depth_m`; default the ground image size.
        num_particles: N.
        res_m_per_px: the map and BEV resolution.
        generator: for the random images and poses; default one seeded with 0.

    Returns:
        rgb (1, 3, S, S), depth_m (1, H_d, W_d), K (1, 3, 3), T_robot_camera (1, 4, 4),
        res_m_per_px (1,), crop_rgb (1, 3, S_a, S_a), poses_local (N, 3), T_local_feat (3, 3); float32.
    """
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    side, crop_px = model.config.ground_image_px, model.config.aerial_crop_px
    depth_h, depth_w = depth_hw or (side, side)
    focal = side / 2
    K = torch.tensor([[focal, 0.0, side / 2 - 0.5], [0.0, focal, side / 2 - 0.5], [0.0, 0.0, 1.0]])
    pitch = math.radians(10.0)
    R_pitch = torch.tensor(
        [[math.cos(pitch), 0.0, math.sin(pitch)], [0.0, 1.0, 0.0], [-math.sin(pitch), 0.0, math.cos(pitch)]]
    )
    R_robot_optical = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T_robot_camera = torch.eye(4)
    T_robot_camera[:3, :3] = R_pitch @ R_robot_optical
    T_robot_camera[2, 3] = 1.5
    # Ray of each depth pixel's centre (in image pixels, integer-centred) → its robot-frame z slope.
    v = (torch.arange(depth_h, dtype=torch.float32) + 0.5) * side / depth_h - 0.5
    u = (torch.arange(depth_w, dtype=torch.float32) + 0.5) * side / depth_w - 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    rays = torch.stack([(uu - K[0, 2]) / focal, (vv - K[1, 2]) / focal, torch.ones_like(uu)], dim=-1)
    rays_z = (rays @ T_robot_camera[:3, :3].T)[..., 2]  # robot z per unit optical depth
    depth_m = torch.where(rays_z < 0, -1.5 / rays_z.clamp(max=-1e-6), torch.zeros_like(rays_z))
    half_m = crop_px * res_m_per_px / 2
    T_local_crop = torch.tensor([[res_m_per_px, 0.0, -half_m], [0.0, -res_m_per_px, half_m], [0.0, 0.0, 1.0]])
    poses = _random_poses(num_particles, gen)
    return {
        "rgb": torch.rand(1, 3, side, side, generator=gen),
        "depth_m": depth_m[None],
        "K": K[None],
        "T_robot_camera": T_robot_camera[None],
        "res_m_per_px": torch.tensor([res_m_per_px]),
        "crop_rgb": torch.rand(1, 3, crop_px, crop_px, generator=gen),
        "poses_local": poses,
        "T_local_feat": feature_transform(T_local_crop, AERIAL_FEATURE_STRIDE),
    }


def _random_poses(count: int, generator: torch.Generator) -> Tensor:
    """(count, 3) poses uniform within ±10 m of the map-local origin, any heading in [−π, π)."""
    xy = 20 * torch.rand(count, 2, generator=generator) - 10
    yaw = 2 * math.pi * torch.rand(count, 1, generator=generator) - math.pi
    return torch.cat([xy, yaw], dim=-1)


@torch.no_grad()
def reference_values(modules: Mapping[str, nn.Module], inputs: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Every named graph value (inputs, intermediates, outputs) computed by the PyTorch graph modules.

    Args:
        modules: `onnx_graph_modules(model)`.
        inputs: the pipeline inputs (see `example_inputs`).

    Returns:
        `inputs` plus features, bev, valid, G, C_logits, log_sigma2, F_aerial and scores.
    """
    values = dict(inputs)
    values["features"] = modules["ground_encoder"](values["rgb"])
    values["bev"], values["valid"] = modules["bev_mapper"](
        values["features"], values["depth_m"], values["K"], values["T_robot_camera"], values["res_m_per_px"]
    )
    values["G"], values["C_logits"], values["log_sigma2"] = modules["bev_encoder"](values["bev"], values["valid"])
    values["F_aerial"] = modules["aerial_encoder"](values["crop_rgb"])
    values["scores"] = modules["patch_scoring"](*(values[name] for name in _SCORING_INPUTS))
    return values


# --------------------------------------------------------------------------------------------------
# Export


def _export_graph(
    module: nn.Module,
    inputs: tuple[TensorSpec, ...],
    outputs: tuple[TensorSpec, ...],
    example: Mapping[str, Tensor],
    path: Path,
    opset: int,
) -> None:
    args = tuple(example[spec.name] for spec in inputs)
    dynamic = [
        {axis: torch.export.Dim(size, min=1) for axis, size in enumerate(spec.shape) if isinstance(size, str)} or None
        for spec in inputs
    ]
    # Quiet the translator's notes (e.g. "attribute type is ambiguous" for empty attribute lists).
    loggers = [logging.getLogger(name) for name in ("onnxscript", "onnx_ir")]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.ERROR)
    try:
        program = torch.onnx.export(
            module,
            args,
            input_names=[s.name for s in inputs],
            output_names=[s.name for s in outputs],
            opset_version=opset,
            dynamo=True,
            dynamic_shapes=tuple(dynamic) if any(d is not None for d in dynamic) else None,
            external_data=False,
            verbose=False,
        )
    finally:
        for logger, level in zip(loggers, levels):
            logger.setLevel(level)
    program.save(str(path), external_data=False)


def export_onnx(
    model: BevPatchNet,
    out_dir: Path | str,
    *,
    opset: int = DEFAULT_OPSET,
    depth_hw: tuple[int, int] | None = None,
    source: Mapping[str, Any] | None = None,
) -> ExportResult:
    """Write the five sub-graphs of `model` and their JSON description into `out_dir`.

    The model is copied to the CPU in eval mode (dropout off); `model` itself is not changed.

    Args:
        model: the network.
        out_dir: folder to write into (created; existing files of the same names are replaced).
        opset: ONNX opset, ≥ `MIN_OPSET` (see `DEFAULT_OPSET`).
        depth_hw: (H_d, W_d) of the depth input of `bev_mapper.onnx`; default the ground image size.
        source: where the weights came from (e.g. `{"checkpoint": ..., "git_revision": ...}` or
            `{"seed": 0}`), recorded in the manifest as is (JSON-serialisable values).

    Returns:
        An `ExportResult` (paths, specs, per-graph export times).

    Raises:
        ValueError: `opset` below `MIN_OPSET`, or a non-positive `depth_hw`.
        ModuleNotFoundError: the `onnxscript` package (the exporter's translator) is not installed.
    """
    if importlib.util.find_spec("onnxscript") is None:
        raise ModuleNotFoundError(
            "ONNX export needs the 'onnxscript' package: pip install onnxscript", name="onnxscript"
        )
    if opset < MIN_OPSET:
        raise ValueError(f"opset must be ≥ {MIN_OPSET} (ScatterElements with reduction='max'), got {opset}")
    if depth_hw is not None and (len(depth_hw) != 2 or min(depth_hw) <= 0):
        raise ValueError(f"depth_hw must be two positive sizes (H_d, W_d), got {depth_hw}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model = copy.deepcopy(model).to("cpu", torch.float32).eval()
    modules = onnx_graph_modules(model)
    specs = graph_specs(model, depth_hw=depth_hw)
    # Trace with real intermediate values (a non-empty valid mask for the scoring graph's NonZero).
    example = reference_values(modules, example_inputs(model, depth_hw=depth_hw))
    graphs: dict[str, GraphExport] = {}
    for name in GRAPH_NAMES:
        inputs, outputs = specs[name]
        path = out_dir / f"{name}.onnx"
        start = time.perf_counter()
        _export_graph(modules[name], inputs, outputs, example, path, opset)
        graphs[name] = GraphExport(
            name=name,
            path=path,
            inputs=inputs,
            outputs=outputs,
            export_s=time.perf_counter() - start,
            size_bytes=path.stat().st_size,
        )
    manifest = _manifest(model, graphs, opset, source)
    manifest_path = out_dir / MANIFEST_NAME
    manifest_path.write_text(json.dumps(manifest, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
    return ExportResult(out_dir=out_dir, graphs=graphs, manifest_path=manifest_path, manifest=manifest)


def _manifest(
    model: BevPatchNet, graphs: Mapping[str, GraphExport], opset: int, source: Mapping[str, Any] | None
) -> dict[str, Any]:
    from importlib.metadata import PackageNotFoundError, version

    def installed(package: str) -> str:
        try:
            return version(package)
        except PackageNotFoundError:
            return "unknown"

    return {
        "format": MANIFEST_FORMAT,
        "opset": opset,
        "exporter": {"torch": torch.__version__, "onnxscript": installed("onnxscript"), "dynamo": True},
        "model": {"config": model.config.model_dump(mode="json"), "weights": dict(source or {})},
        "conventions": {
            "batch": "every graph runs one frame / one crop (batch 1); only 'N' (particles) is dynamic",
            "map_local": "map-local metres: UTM minus the map's origin_utm (x east, y north); θ in radians, "
            "counter-clockwise from east",
            "pipeline": "features = ground_encoder(rgb); bev, valid = bev_mapper(features, depth_m, K, "
            "T_robot_camera, res_m_per_px); G, C_logits, log_sigma2 = bev_encoder(bev, valid); "
            "F_aerial = aerial_encoder(crop_rgb); scores = patch_scoring(G, C_logits, valid, F_aerial, "
            "poses_local, T_local_feat, res_m_per_px)",
        },
        "graphs": {
            name: {
                "file": graph.path.name,
                "inputs": [s.to_dict() for s in graph.inputs],
                "outputs": [s.to_dict() for s in graph.outputs],
                "export_s": round(graph.export_s, 3),
                "size_bytes": graph.size_bytes,
            }
            for name, graph in graphs.items()
        },
    }


# --------------------------------------------------------------------------------------------------
# Parity with PyTorch


def onnxruntime_parity(
    model: BevPatchNet,
    out_dir: Path | str,
    inputs: Mapping[str, Tensor] | None = None,
    *,
    particle_counts: tuple[int, ...] = (7, 300),
) -> dict[str, float]:
    """Run every exported graph on onnxruntime (CPU) and compare it with `model` in PyTorch.

    Each graph is fed the PyTorch values of its inputs (so a difference is that graph's own); the scoring
    graph is run once per particle count, with the first N poses of `inputs` or, beyond those, poses
    drawn like `example_inputs`'.

    Args:
        model: the network the graphs were exported from (put in eval mode on a copy, on the CPU).
        out_dir: the folder `export_onnx` wrote.
        inputs: the pipeline inputs (as `example_inputs` returns, sized like `graph_specs` says);
            default `example_inputs(model)` at the depth size recorded in the manifest.
        particle_counts: the N to score with.

    Returns:
        The max absolute difference of each output, keyed "graph/output" (booleans compared as 0 / 1;
        the scores as "patch_scoring/scores[N=…]").

    Raises:
        FileNotFoundError: a graph or the manifest is missing from `out_dir`.
    """
    import onnxruntime

    out_dir = Path(out_dir)
    manifest_path = out_dir / MANIFEST_NAME
    if not manifest_path.is_file():
        raise FileNotFoundError(f"{manifest_path}: no ONNX export manifest (run export_onnx first)")
    manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    model = copy.deepcopy(model).to("cpu", torch.float32).eval()
    modules = onnx_graph_modules(model)
    if inputs is None:
        depth_shape = next(s["shape"] for s in manifest["graphs"]["bev_mapper"]["inputs"] if s["name"] == "depth_m")
        inputs = example_inputs(model, depth_hw=tuple(depth_shape[1:]), num_particles=max(particle_counts))
    values = reference_values(modules, inputs)
    diffs: dict[str, float] = {}
    for name in GRAPH_NAMES:
        path = out_dir / manifest["graphs"][name]["file"]
        if not path.is_file():
            raise FileNotFoundError(f"{path}: exported graph '{name}' is missing")
        session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        input_names = [i.name for i in session.get_inputs()]
        output_names = [o.name for o in session.get_outputs()]
        runs = [(values, "")]
        if name == "patch_scoring":
            runs = []
            for count in particle_counts:
                poses = _poses_for_count(values["poses_local"], count)
                run_values = {**values, "poses_local": poses}
                with torch.no_grad():
                    run_values["scores"] = modules[name](*(run_values[n] for n in input_names))
                runs.append((run_values, f"[N={count}]"))
        for run_values, suffix in runs:
            feed = {n: run_values[n].numpy() for n in input_names}
            for output, got in zip(output_names, session.run(output_names, feed)):
                want = run_values[output].numpy()
                if got.shape != want.shape:
                    raise ValueError(f"{path}: output {output} has shape {got.shape}, PyTorch gives {want.shape}")
                diff = abs(got.astype("float64") - want.astype("float64"))
                diffs[f"{name}/{output}{suffix}"] = float(diff.max()) if diff.size else 0.0
    return diffs


def _poses_for_count(poses: Tensor, count: int) -> Tensor:
    """The first `count` poses, extended with seeded poses within ±10 m of the origin when too few."""
    if count <= poses.shape[0]:
        return poses[:count]
    return torch.cat([poses, _random_poses(count - poses.shape[0], torch.Generator().manual_seed(count))])
