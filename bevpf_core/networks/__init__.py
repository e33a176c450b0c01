"""The BEV–aerial feature network of BEV-Patch-PF, one module per part.

`backbone` (timm features + local weights), `upernet`, `ground_encoder`, `bev_grid` (the BEV cell
convention), `bev_mapper` (Lift-Splat), `bev_encoder`, `aerial_encoder`, `patch_sampler`, `scoring`,
and `model` (`BevPatchNet` and the registry of configs).
"""

from bevpf_core.networks.aerial_encoder import AERIAL_FEATURE_STRIDE, AerialEncoder
from bevpf_core.networks.backbone import Backbone, PretrainedWeightsError
from bevpf_core.networks.bev_encoder import BevEncoder
from bevpf_core.networks.bev_grid import bev_cell_centres, bev_index_to_robot, robot_to_bev_index
from bevpf_core.networks.bev_mapper import BevMapper, lift_feature_pixels, splat_softmax
from bevpf_core.networks.ground_encoder import GroundEncoder
from bevpf_core.networks.model import (
    MODEL_CONFIGS,
    BevOutput,
    BevPatchNet,
    build_model,
    empty_model,
    lite_config,
    model_config,
    paper_config,
    paper_fast_config,
)
from bevpf_core.networks.patch_sampler import feature_transform, patch_grid, sample_patches
from bevpf_core.networks.scoring import chunk_size_for_budget, score_poses
from bevpf_core.networks.upernet import UPerNet

__all__ = [
    "AERIAL_FEATURE_STRIDE",
    "MODEL_CONFIGS",
    "AerialEncoder",
    "Backbone",
    "BevEncoder",
    "BevMapper",
    "BevOutput",
    "BevPatchNet",
    "GroundEncoder",
    "PretrainedWeightsError",
    "UPerNet",
    "bev_cell_centres",
    "bev_index_to_robot",
    "build_model",
    "chunk_size_for_budget",
    "empty_model",
    "feature_transform",
    "lift_feature_pixels",
    "lite_config",
    "model_config",
    "paper_config",
    "paper_fast_config",
    "patch_grid",
    "robot_to_bev_index",
    "sample_patches",
    "score_poses",
    "splat_softmax",
]
