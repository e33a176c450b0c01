"""The schema of the training config (`configs/training/*.yaml`).

The defaults are the published recipe (paper Sec. IV-B, docs/design.md §3.3). Where the paper and the authors'
released code differ, a field selects between them and its description says which is which.
Distances are metres, angles radians; pixel counts carry a `_px` suffix.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, model_validator

from bevpf_core.config.base import Schema


class NegativesConfig(Schema):
    """The candidate poses every training sample is scored at: 1 positive (the ground truth) + `count` negatives."""

    count: int = Field(63, ge=1, description="Negative poses per positive (paper: 63).")
    min_dist_m: float = Field(5.0, ge=0, description="Smallest distance of a negative from the positive.")
    max_dist_m: float = Field(100.0, gt=0, description="Largest distance of a negative from the positive.")
    max_yaw_rad: float = Field(
        math.pi / 2, ge=0, le=math.pi, description="Heading offsets are uniform in [−max, +max] (paper: ±90°)."
    )
    radial_power: float = Field(
        0.3,
        gt=0,
        description="Distances d have CDF (d^p − min^p) / (max^p − min^p): 2 = uniform over the annulus' area, "
        "1 = uniform in d, smaller = more near misses (authors' code: 0.3).",
    )
    crop_margin_px: int = Field(
        50, ge=0, description="Negatives lie at least this far inside the aerial crop's edge (authors' code: 50 of 768)."
    )
    cross_batch: bool = Field(
        True, description="Also use the other samples' positive patches as negatives (authors' code; not in the paper)."
    )
    cross_batch_min_dist_m: float = Field(
        5.0, ge=0, description="Another sample's positive counts as a negative only when at least this far away."
    )

    @model_validator(mode="after")
    def _ordered(self) -> NegativesConfig:
        if self.max_dist_m <= self.min_dist_m:
            raise ValueError(f"max_dist_m={self.max_dist_m} must exceed min_dist_m={self.min_dist_m}")
        return self


class LossConfig(Schema):
    """The objective: uncertainty-weighted InfoNCE + λ_d · distinctiveness BCE (paper Sec. III-D)."""

    temperature_init: float = Field(0.05, gt=0, description="Initial InfoNCE temperature τ (learnable).")
    temperature_min: float = Field(0.01, gt=0, description="Lower bound of τ.")
    uncertainty_weighting: bool = Field(
        True, description="L_match = exp(−u)·NCE + u with u = log σ² (authors' code form of NCE/σ² + log σ²)."
    )
    distinct_weight: float = Field(1.0, ge=0, description="λ_d, weight of the distinctiveness BCE (0 disables it).")
    distinct_pos_coeff: float = Field(10.0, ge=0, description="c_p in C* = sigmoid(c_p·φ⁺)·sigmoid(c_m·(φ⁺ − φ⁻_hard)).")
    distinct_margin_coeff: float = Field(2.0, ge=0, description="c_m in the same target.")

    @model_validator(mode="after")
    def _temperature_order(self) -> LossConfig:
        if self.temperature_init < self.temperature_min:
            raise ValueError(
                f"temperature_init={self.temperature_init} is below temperature_min={self.temperature_min}"
            )
        return self


class AugmentConfig(Schema):
    """Training-time augmentations (validation uses none of them, except a fixed crop-centre offset)."""

    color_jitter: float = Field(
        1.0,
        ge=0,
        description="Strength s of the colour jitter, drawn independently for the ground image and the aerial "
        "crop: brightness and contrast ±0.2·s, saturation ±0.5·s, hue ±0.1·s turns (authors' code); 0 disables it.",
    )
    depth_dropout: float = Field(0.2, ge=0, lt=1, description="Share of depth pixels set invalid (authors' code: 0.2).")
    map_res_range_m_per_px: tuple[float, float] | None = Field(
        (0.15, 0.45),
        description="The aerial crop is resampled to a resolution drawn uniformly from this range and the BEV is "
        "built at that resolution (paper: 0.15–0.45); None keeps the map's own.",
    )
    crop_center_jitter_px: float = Field(
        160.0,
        ge=0,
        description="The crop centre is offset from the true position by up to this many crop pixels per axis "
        "(scales with the resolution, as in the authors' code: 50 m at 0.3 m/px); keep it below half the crop "
        "minus the BEV's reach so the positive patch stays inside the crop.",
    )

    @model_validator(mode="after")
    def _range(self) -> AugmentConfig:
        r = self.map_res_range_m_per_px
        if r is not None and not (0 < r[0] <= r[1]):
            raise ValueError(f"map_res_range_m_per_px must be 0 < low ≤ high, got {r}")
        return self


class ValidationConfig(Schema):
    """Validation on held-out routes: the same 1 + `negatives.count` candidates, drawn with a fixed seed."""

    splits: list[str] = Field(
        default_factory=lambda: ["seen_test", "unseen_test"], description="Manifest splits to validate on."
    )
    max_frames_per_split: int = Field(
        200, ge=1, description="Frames per split, evenly spaced over its routes (all when fewer)."
    )
    every_epochs: int = Field(1, ge=1, description="Validate after every this many epochs (and after the last).")
    batch_size: int = Field(8, ge=1, description="Frames per forward pass.")
    seed: int = Field(1234, description="Seed of the validation negatives and crop offsets (fixed across epochs).")
    best_metric: str | None = Field(
        None,
        description="History key (e.g. 'unseen_test/z_sep', higher is better) that selects `best.pt` and the "
        "shipped weights; None: ship the last epoch. The manifest's held-out splits are test routes, so "
        "selecting on them is selection on the test set.",
    )


class TrainingConfig(Schema):
    """Training of the BEV-Patch network (docs/design.md §3.3, paper Sec. IV-B)."""

    epochs: int = Field(20, gt=0, description="Passes over the training frames.")
    max_steps_per_epoch: int | None = Field(
        None, gt=0, description="Cap on optimiser steps per epoch (None: every training frame once)."
    )
    batch_size: int = Field(4, gt=0, description="Frames per optimiser step (paper: 4 per GPU).")
    frame_stride: int = Field(
        1, ge=1, description="Use every k-th frame of each training route (neighbouring frames are near duplicates)."
    )
    lr: float = Field(1e-4, gt=0, description="AdamW learning rate (paper: 1e-4).")
    weight_decay: float = Field(1e-3, ge=0, description="AdamW weight decay (paper: 1e-3).")
    backbone_lr_scale: float = Field(
        0.1, ge=0, description="Learning-rate factor of trainable backbone parameters (authors' code: 0.1)."
    )
    temperature_lr_scale: float = Field(
        0.1, ge=0, description="Learning-rate factor of the temperature, which gets no weight decay (authors' code: 0.1)."
    )
    schedule: Literal["cosine", "constant"] = Field(
        "cosine", description="Learning-rate schedule after the warm-up: cosine decay to 0 over all steps, or constant."
    )
    warmup_steps: int = Field(100, ge=0, description="Linear learning-rate warm-up, in optimiser steps.")
    grad_clip_norm: float | None = Field(1.0, gt=0, description="Clip the gradient norm to this (None: no clipping).")
    amp: Literal["auto", "off", "bf16", "fp16"] = Field(
        "auto",
        description="Mixed precision: 'auto' = bf16 autocast on CUDA devices that support it, else fp16 with a "
        "gradient scaler, off on the CPU; 'bf16' / 'fp16' force it (bf16 on the CPU is allowed but rarely faster).",
    )
    num_workers: int = Field(1, ge=0, le=8, description="DataLoader worker processes decoding frames (0: in the main process).")
    log_every_steps: int = Field(10, ge=1, description="Refresh the progress bar's running metrics every this many steps.")
    checkpoint_every_steps: int | None = Field(
        None, gt=0, description="Also write `last.pt` every this many steps (None: at the end of each epoch only)."
    )
    export_half: bool = Field(True, description="Store the shipped weights (`weights.pt`) as float16.")
    seed: int = Field(0, description="Seed of the initial weights, the shuffling and the augmentations.")
    negatives: NegativesConfig = Field(default_factory=NegativesConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    augment: AugmentConfig = Field(default_factory=AugmentConfig)
    validation: ValidationConfig = Field(default_factory=ValidationConfig)
