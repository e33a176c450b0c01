"""`BevPatchNet`: the BEV–aerial feature network (paper Sec. III-C), and the registry of its configs.

Usage::

    net = build_model("lite").eval()
    bev = net.encode_ground(rgb, depth_m, K, T_robot_camera, res_m_per_px=0.3)   # one frame, B = 1
    F = net.encode_aerial(crop_rgb)                                               # (1, D, H_a, W_a)
    scores = net.score(bev, F, poses_local, feature_transform(T_local_crop))      # (N,)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.overrides import TorchFunctionMode

from bevpf_core.config.model import ModelConfig
from bevpf_core.networks.aerial_encoder import AerialEncoder
from bevpf_core.networks.bev_encoder import BevEncoder
from bevpf_core.networks.bev_mapper import BevMapper
from bevpf_core.networks.ground_encoder import GroundEncoder
from bevpf_core.networks.scoring import score_poses

__all__ = [
    "MODEL_CONFIGS",
    "BevOutput",
    "BevPatchNet",
    "build_model",
    "empty_model",
    "lite_config",
    "model_config",
    "paper_config",
    "paper_fast_config",
    "seeded_model",
]


@dataclass(frozen=True)
class BevOutput:
    """What the ground branch produces for B frames.

    Attributes:
        G: (B, D, H_b, W_b) BEV matching features (unnormalised).
        C_logits: (B, 1, H_b, W_b) distinctiveness logits (distinctiveness = sigmoid).
        valid: (B, 1, H_b, W_b) bool, cells with at least one lifted point.
        log_sigma2: (B,) frame-level uncertainty log σ².
        res_m_per_px: (B,) metres per BEV cell (the map resolution it was built for).

    Convention: BEV cells as in `bevpf_core.networks.bev_grid` (row 0 farthest ahead, robot at the
    bottom-centre cell (H_b − 1, W_b // 2), columns to the robot's right).
    """

    G: Tensor
    C_logits: Tensor
    valid: Tensor
    log_sigma2: Tensor
    res_m_per_px: Tensor


class BevPatchNet(nn.Module):
    """Ground encoder → BEV mapper → BEV encoder; aerial encoder; patch scoring.

    Args:
        config: the architecture (see `ModelConfig`); backbone weights are loaded from its local paths.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config.model_copy(deep=True)
        c = self.config
        self.bev_hw = (c.bev_cells, c.bev_cells)
        self.ground_encoder = GroundEncoder(
            c.ground_backbone,
            out_channels=c.ground_hidden_dim,
            stride=c.ground_feature_stride,
            weights_path=c.ground_weights_path,
            frozen=c.freeze_ground_backbone,
            pooling=c.upernet_pooling,
            dropout=c.dropout,
        )
        self.bev_mapper = BevMapper(
            c.ground_hidden_dim,
            bev_hw=self.bev_hw,
            min_depth_m=c.lift_min_depth_m,
            max_depth_m=c.lift_max_depth_m,
            upsample=c.lift_upsample,
            weight_net=c.lift_weight_net,
        )
        self.bev_encoder = BevEncoder(
            c.ground_hidden_dim,
            c.bev_hidden_dim,
            c.feature_dim,
            residual_blocks=c.bev_residual_blocks,
            attention_blocks=c.bev_attention_blocks,
            attention_heads=c.bev_attention_heads,
            positional_encoding=c.bev_positional_encoding,
            pooling=c.upernet_pooling,
            dropout=c.dropout,
        )
        self.aerial_encoder = AerialEncoder(
            c.aerial_backbone,
            out_channels=c.feature_dim,
            proj_channels=c.aerial_proj_dims,
            weights_path=c.aerial_weights_path,
            frozen=c.freeze_aerial_backbone,
        )

    def encode_ground(
        self, rgb: Tensor, depth_m: Tensor, K: Tensor, T_robot_camera: Tensor, res_m_per_px: float | Tensor
    ) -> BevOutput:
        """The BEV of B onboard RGB-D frames.

        Args:
            rgb: (B, 3, H, W) float RGB in [0, 1], H and W multiples of 32 (the config's
                `ground_image_px` square is what the published model uses).
            depth_m: (B, H_d, W_d) z-depth in metres registered to `rgb` (same field of view, any
                resolution); 0 or NaN = invalid.
            K: (B, 3, 3) intrinsics of `rgb` at its (H, W) (rescale them with the image).
            T_robot_camera: (B, 4, 4) camera optical (z forward, x right, y down) → robot
                (x forward, y left, z up).
            res_m_per_px: metres per BEV cell, a float or (B,): the aerial map's resolution.

        Returns:
            A `BevOutput`.
        """
        batch = _check_ground_inputs(rgb, depth_m, K, T_robot_camera)
        res = torch.as_tensor(res_m_per_px, dtype=torch.float32, device=rgb.device).reshape(-1)
        if res.numel() not in (1, batch) or not bool((res > 0).all()):
            raise ValueError(f"res_m_per_px must be one positive value or {batch}, got {res.tolist()}")
        res = res.expand(batch).clone()
        features = self.ground_encoder(rgb)
        depth_m = depth_m.to(rgb.device)
        bev, valid = self.bev_mapper(features, depth_m, K, T_robot_camera, res, image_hw=tuple(rgb.shape[-2:]))
        G, C_logits, log_sigma2 = self.bev_encoder(bev.to(features.dtype), valid)
        return BevOutput(G=G, C_logits=C_logits, valid=valid, log_sigma2=log_sigma2, res_m_per_px=res)

    def encode_aerial(self, crop_rgb: Tensor) -> Tensor:
        """The aerial feature map F.

        Args:
            crop_rgb: (B, 3, H, W) float RGB in [0, 1] of north-up crops, sides multiples of 16.

        Returns:
            (B, D, H / 4, W / 4); its pixel → map-local transform is
            `feature_transform(T_local_crop, 4)`.
        """
        return self.aerial_encoder(crop_rgb)

    def score(self, bev: BevOutput, F_aerial: Tensor, poses_local: Tensor, T_local_feat: Tensor) -> Tensor:
        """Matching score of each pose (paper Eq. 3, normalisation per `config.score_normalization`).

        Args:
            bev: the ground branch's output for B frames.
            F_aerial: (B, D, H_a, W_a) aerial features.
            poses_local: (N, 3) poses (x, y, θ) in map-local metres / radians when B = 1, or (B, N, 3).
            T_local_feat: (3, 3) or (B, 3, 3) feature pixel → map-local transform.

        Returns:
            (N,) scores for (N, 3) poses, else (B, N); each in [−1, 1].
        """
        single = poses_local.ndim == 2
        poses = poses_local[None] if single else poses_local
        T = T_local_feat if T_local_feat.ndim == 3 else T_local_feat[None].expand(poses.shape[0], 3, 3)
        scores = score_poses(
            bev.G,
            bev.C_logits,
            bev.valid,
            F_aerial,
            poses.to(F_aerial.device),
            T.to(F_aerial.device),
            bev.res_m_per_px,
            normalization=self.config.score_normalization,
            memory_budget_bytes=self.config.score_memory_budget_mib * 2**20,
        )
        return scores[0] if single else scores


def _check_ground_inputs(rgb: Tensor, depth_m: Tensor, K: Tensor, T_robot_camera: Tensor) -> int:
    """The batch size of valid `encode_ground` inputs; a ValueError naming the argument otherwise."""
    if rgb.ndim != 4 or rgb.shape[1] != 3 or not rgb.is_floating_point():
        raise ValueError(f"rgb must be a float (B, 3, H, W) tensor in [0, 1], got {tuple(rgb.shape)} {rgb.dtype}")
    batch = rgb.shape[0]
    expected = {
        "depth_m": (depth_m, (batch, None, None)),
        "K": (K, (batch, 3, 3)),
        "T_robot_camera": (T_robot_camera, (batch, 4, 4)),
    }
    for name, (tensor, shape) in expected.items():
        if tensor.ndim != len(shape) or any(want is not None and got != want for got, want in zip(tensor.shape, shape)):
            wanted = "(" + ", ".join("·" if w is None else str(w) for w in shape) + ")"
            raise ValueError(f"{name} must have shape {wanted} for B = {batch} images, got {tuple(tensor.shape)}")
    if not depth_m.is_floating_point():
        raise ValueError(f"depth_m must be float metres, got {depth_m.dtype} (convert integer millimetres first)")
    return batch


def paper_config() -> ModelConfig:
    """The published network as the authors' code builds it (github.com/ut-amrl/bev-patch-pf, `src/model`).

    Frozen DINOv3 ConvNeXt-Tiny encoders, 512² ground image, 768² aerial crop, 224² BEV, D = 32 (paper
    Sec. IV-B); ground features (128² at stride 4) upsampled to the 512² depth image before lifting, splat
    weights from a 3×3 conv + GroupNorm with a learnt temperature; a BEV encoder of 2 residual blocks
    (224² → 56²), 3 self-attention blocks at 56² with 2-D positional encoding and a 3-level UPerNet; the
    pyramid pooling of both UPerNets with the authors' fixed-stride windows (authors' code, each). The
    paper's text describes 3 residual blocks and a two-layer weight MLP: see `paper_fast`.
    """
    return ModelConfig(
        name="paper",
        lift_upsample=4,
        lift_weight_net="conv3x3",
        bev_residual_blocks=2,
        bev_attention_blocks=3,
        bev_positional_encoding=True,
        upernet_pooling="strided",
    )


def paper_fast_config() -> ModelConfig:
    """`paper`'s sizes with the cheaper choices `paper` had before it matched the authors' code (ours): lifting
    at feature resolution (128² points) with a 1×1 weight MLP, 3 residual blocks and no attention, a 4-level
    UPerNet, adaptive pooling. It is the paper's text (3 residual blocks, a two-layer MLP) and builds what
    `paper` checkpoints saved before then hold; docs/results/bench/modules_paper.md times both."""
    return ModelConfig(name="paper_fast")  # the schema's defaults


def lite_config() -> ModelConfig:
    """A network for two CPU cores, trainable from scratch: ConvNeXt-Atto encoders (trainable),
    256² ground image, 384² aerial crop (115 m at 0.3 m/px), 128² BEV (38 m), D = 16."""
    return ModelConfig(
        name="lite",
        ground_backbone="convnext_atto",
        freeze_ground_backbone=False,
        ground_image_px=256,
        ground_hidden_dim=32,
        lift_upsample=2,
        bev_cells=128,
        bev_hidden_dim=32,
        aerial_backbone="convnext_atto",
        freeze_aerial_backbone=False,
        aerial_crop_px=384,
        aerial_proj_dims=(32, 32, 16),
        feature_dim=16,
    )


MODEL_CONFIGS: dict[str, Callable[[], ModelConfig]] = {
    "paper": paper_config,
    "paper_fast": paper_fast_config,
    "lite": lite_config,
}
"""Registered architectures, by name (explicit factories; `configs/model/<name>.yaml` mirrors each)."""


def model_config(name: str) -> ModelConfig:
    """The registered config `name` (a fresh copy)."""
    try:
        return MODEL_CONFIGS[name]()
    except KeyError:
        raise KeyError(f"unknown model '{name}'; registered: {sorted(MODEL_CONFIGS)}") from None


def build_model(config: ModelConfig | str) -> BevPatchNet:
    """A `BevPatchNet` from a config or a registered name."""
    return BevPatchNet(model_config(config) if isinstance(config, str) else config)


class _SkipFillsOnMeta(TorchFunctionMode):
    """Makes the value fills of weight initialisation no-ops on meta tensors.

    A meta tensor holds no values, so a fill changes nothing, yet it costs: torch runs fills on the
    meta device as Python decompositions, which made a plain meta-device build of `lite` slower than
    initialising real weights (0.44 against 0.27 CPU seconds). Fills of tensors on a real device run
    as usual.
    """

    _FILLS = frozenset(
        {
            # In-place tensor methods (timm's `trunc_normal_`; zeroed biases, filled norm weights).
            Tensor.uniform_, Tensor.normal_, Tensor.erfinv_, Tensor.clamp_,
            Tensor.mul_, Tensor.add_, Tensor.zero_, Tensor.fill_,
            # `torch.nn.init` functions that dispatch to modes themselves (the target as `tensor=`):
            # a mode is suspended while it handles a call, so it never sees the fills they make inside.
            nn.init.uniform_, nn.init.normal_, nn.init.constant_, nn.init.kaiming_uniform_,
        }
    )

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in self._FILLS:
            target = args[0] if args else kwargs["tensor"]
            if target.is_meta:
                return target
        return func(*args, **kwargs)


def empty_model(config: ModelConfig | str) -> BevPatchNet:
    """The architecture of `config` without weights, to load a state dict into with `assign=True`.

    Parameters and persistent buffers are on the meta device: building it allocates and initialises
    no weights and draws nothing from the global generator. Only what no state dict holds (the
    backbones' input normalisation) is real. Backbone weight paths are ignored.

    Usage::

        net = empty_model(config)
        net.load_state_dict(state, strict=True, assign=True)   # the state's tensors become the weights
    """
    config = model_config(config) if isinstance(config, str) else config
    config = config.model_copy(update={"ground_weights_path": None, "aerial_weights_path": None})
    with torch.device("meta"), _SkipFillsOnMeta():
        return BevPatchNet(config)


def seeded_model(config: ModelConfig | str, seed: int = 0) -> BevPatchNet:
    """A network with reproducible random weights, in eval mode.

    Module constructors (torch, timm) draw from the global generator and take none of their own, so the
    construction runs on a forked global state seeded with `seed`; the caller's random stream is untouched.

    Args:
        config: a `ModelConfig` or a key of `bevpf_core.networks.MODEL_CONFIGS` ("lite", "paper", "paper_fast").
        seed: the weights' seed.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = build_model(config)
    return model.eval()
