"""Typed configuration schemas, one per component.

The schemas are the source of truth; YAML files in `configs/` are data validated against them.
Unknown keys are errors (`extra="forbid"`). Angles are radians, distances metres, times seconds;
anything else carries a unit suffix in its name.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

from pydantic import ConfigDict, Field

from bevpf_core.config.base import Schema
from bevpf_core.config.localization import GlobalInitConfig, HealthConfig, RecoveryConfig
from bevpf_core.config.model import ModelConfig
from bevpf_core.config.training import TrainingConfig


MAX_INIT_SIGMA_XY_M = 10_000.0
"""The widest initial position spread (std, m): wider is a global search (`GlobalInitConfig`), not a spread."""
MAX_INIT_SIGMA_YAW_RAD = 2 * math.pi
"""The widest initial heading spread (std, rad): beyond a turn the heading is uniform anyway."""


class FilterConfig(Schema):
    """The particle filter (docs/design.md §3.1: paper Sec. III-B, IV-B and the authors' released code).

    Every number must be finite (``allow_inf_nan=False``); the console validates every parameter change
    and every initial spread against this schema (`app.console.params.validate_params`).
    """

    model_config = ConfigDict(**Schema.model_config, allow_inf_nan=False)

    num_particles: int = Field(128, gt=0, description="Number of particles N.")
    init_sigma_xy_m: float = Field(3.0, ge=0, le=MAX_INIT_SIGMA_XY_M,
                                   description="Std of the Gaussian initialisation in x and y.")
    init_sigma_yaw_rad: float = Field(math.radians(10.0), ge=0, le=MAX_INIT_SIGMA_YAW_RAD,
                                      description="Std of the initial heading.")
    motion_noise: Literal["paper", "authors"] = Field(
        "paper",
        description="'paper': σ = frac · |u| per axis; 'authors': σ = frac · |u| · (1 + CV of the last "
        "`cv_window` motions).",
    )
    motion_noise_frac: tuple[float, float, float] = Field(
        (0.1, 0.1, 0.1), description="Noise std as a fraction of the measured motion, per axis (x, y, θ)."
    )
    motion_noise_floor: tuple[float, float, float] = Field(
        (0.01, 0.01, 0.002), description="Lower bound of the noise std per axis (m, m, rad) for each step."
    )
    motion_cv_window: int = Field(5, gt=1, description="Motions in the coefficient of variation ('authors').")
    tau_s: float = Field(1.0, gt=0, description="Likelihood temperature τ_s: log p = α · s / τ_s.")
    use_uncertainty: bool = Field(True, description="Attenuate the likelihood with α(σ²).")
    tau_alpha: float = Field(0.3, gt=0, description="τ_α in α = 1 / (1 + (σ²/τ_α)^γ).")
    gamma: float = Field(2.0, gt=0, description="γ in α = 1 / (1 + (σ²/τ_α)^γ).")
    sigma_ema_rate: float = Field(0.2, gt=0, le=1, description="EMA rate of the smoothed σ².")
    sigma_ema_init: float = Field(1.0, gt=0, description="Initial value of the smoothed σ².")
    ess_threshold_frac: float = Field(0.3, ge=0, le=1, description="Resample when ESS < frac · N.")
    resample_jitter: tuple[float, float, float] = Field(
        (0.1, 0.1, 0.1), description="Std of the jitter added after resampling (m, m, rad); zeros disable it."
    )


class MapConfig(Schema):
    """The geo-referenced orthophoto (the aerial crop's size is the model's `aerial_crop_px`)."""

    path: Path | None = Field(None, description="GeoTIFF of the orthophoto (any CRS; reprojected to UTM).")
    res_m_per_px: float = Field(0.3, gt=0, description="Resolution after reprojection to UTM.")
    cache_dir: Path | None = Field(None, description="Where reprojected maps are cached; None: beside the input.")
    block_cache_mb: float = Field(256.0, ge=0, allow_inf_nan=False,
                                  description="Byte budget (MiB) of the map's decoded-block cache.")


class TopicsConfig(Schema):
    """Topic names per role in a recording; None: the role is absent.

    For the folder layouts (`tartandrive_scene`, `tartandrive_kitti`) the names are the streams
    (files or sub-folders) inside the recording's folder instead of ROS topics.
    """

    rgb: str | None = "/camera/color/image_raw"
    depth: str | None = "/camera/depth/image_raw"
    camera_info: str | None = "/camera/color/camera_info"
    odometry: str | None = "/odom"
    ground_truth: str | None = "/ground_truth/odom"
    gps: str | None = "/gps/fix"
    tf_static: str | None = "/tf_static"


class SourceConfig(Schema):
    """How to read a recording (docs/data_contract.md §2)."""

    kind: Literal["rosbag", "tartandrive_scene", "tartandrive_kitti"] = "rosbag"
    topics: TopicsConfig = Field(default_factory=TopicsConfig)
    robot_frame: str = Field("base_link", description="TF frame of the robot body.")
    camera_frame: str | None = Field(None, description="TF frame of the camera; None: the image header's.")
    T_robot_camera: list[list[float]] | None = Field(
        None, description="4×4 extrinsic overriding /tf_static (camera optical → robot)."
    )
    K: list[list[float]] | None = Field(
        None, description="3×3 intrinsics for recordings without CameraInfo (overrides the topic)."
    )
    ground_truth_axes: Literal["enu", "tartandrive"] = Field(
        "enu",
        description="Axes of the ground-truth poses: 'enu' = UTM easting/northing; 'tartandrive' = "
        "x north, y west (E = -y, N = x, θ = yaw + π/2), as TartanDrive's /odom.",
    )
    depth_pair_tolerance_s: float = Field(0.02, ge=0, description="Max |Δt| between paired RGB and depth.")
    interp_tolerance_s: float = Field(0.2, ge=0, description="Max gap bridged when interpolating poses.")
    gps_interp_tolerance_s: float = Field(
        1.0, ge=0, description="Max gap bridged when interpolating GPS fixes (receivers run at 1–10 Hz)."
    )
    depth_scale_m_per_unit: float = Field(0.001, gt=0, description="Metres per unit of integer depth images.")
    max_depth_m: float = Field(100.0, gt=0, description="Depth beyond this is invalid.")


class ServerConfig(Schema):
    """The web console."""

    host: str = Field("127.0.0.1", description="Bind address; anything but loopback needs a token.")
    port: int = Field(8080, gt=0, lt=65536)
    data_root: Path | None = Field(None, description="Logs and maps may only be opened below this folder.")
    token_env: str = Field("BEVPF_TOKEN", description="Environment variable holding the operator token.")
    private: bool = Field(False, description="Without the token, show nothing (instead of watch-only).")
    max_map_views: int = Field(32, ge=1, description="Map views (viser websockets through /viser) served at once; "
                               "the next is closed with 1013 until one leaves (docs/console_security.md).")
    max_stream_clients: int = Field(64, ge=1, description="State-stream websockets (/api/stream) served at once; "
                                    "the next is closed with 1013 until one leaves.")
    journal_max_mb: float = Field(64.0, gt=0, allow_inf_nan=False,
                                  description="The journal (journal.jsonl) is compacted to what a resume needs "
                                  "when it grows past this (and past twice its size after the last compaction); "
                                  "the full file is kept as journal.<n>.jsonl (docs/console_security.md).")
    journal_keep: int = Field(8, ge=0, description="Compacted-away journals (journal.<n>.jsonl) kept; older ones "
                              "are deleted. 0: none kept.")


class BevpfConfig(Schema):
    """Everything a run needs, one section per component; `--set section.key=value` overrides."""

    filter: FilterConfig = Field(default_factory=FilterConfig)
    map: MapConfig = Field(default_factory=MapConfig)
    model: ModelConfig = Field(default_factory=ModelConfig)
    source: SourceConfig = Field(default_factory=SourceConfig)
    server: ServerConfig = Field(default_factory=ServerConfig)
    training: TrainingConfig = Field(default_factory=TrainingConfig)
    global_init: GlobalInitConfig = Field(default_factory=GlobalInitConfig)
    recovery: RecoveryConfig = Field(default_factory=RecoveryConfig)
    health: HealthConfig = Field(default_factory=HealthConfig)
