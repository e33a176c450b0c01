"""The schema of the training config (`configs/training/*.yaml`)."""

from __future__ import annotations

import math

from pydantic import Field

from bevpf_core.config.base import Schema


class TrainingConfig(Schema):
    """Training of the BEV-Patch network (DESIGN.md §3)."""

    lr: float = Field(1e-4, gt=0)
    weight_decay: float = Field(1e-3, ge=0)
    batch_size: int = Field(8, gt=0)
    epochs: int = Field(20, gt=0)
    grad_clip_norm: float = Field(1.0, gt=0)
    num_negatives: int = Field(63, ge=1, description="Negatives per positive pose.")
    negative_min_dist_m: float = Field(5.0, ge=0)
    negative_max_dist_m: float = Field(100.0, gt=0)
    negative_max_yaw_rad: float = Field(math.pi / 2, ge=0)
    cross_batch_negatives: bool = True
    temperature_init: float = Field(0.05, gt=0)
    temperature_min: float = Field(0.01, gt=0)
    map_res_jitter_m_per_px: tuple[float, float] = (0.15, 0.45)
    seed: int = 0
