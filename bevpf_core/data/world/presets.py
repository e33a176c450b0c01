"""Typed parameters of a synthetic off-road world, and the named presets `demo`, `small` and `canopy`.

A `WorldConfig` plus a seed determines a world completely: terrain, trail network, ground cover and
objects, the aerial orthophoto, the routes, the onboard camera images and the sensor noise. Every field
has a docstring (pydantic reads it as the field's description); unknown keys are errors.

Units: metres, seconds, metres per second; angles in degrees carry a `_deg` suffix (sun and camera
angles are easier to read in degrees); fractions are in [0, 1].
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = [
    "PRESETS",
    "AppearanceConfig",
    "CameraConfig",
    "CoverConfig",
    "DriveConfig",
    "GpsConfig",
    "OdometryConfig",
    "TerrainConfig",
    "TrailConfig",
    "WorldConfig",
    "preset",
]

Season = Literal["summer", "late_summer", "autumn"]
"""Palettes of `aerial.PALETTES`: lush green; dry, yellowed grass; autumn foliage and brown grass."""


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)


def _ordered(name: str, pair: tuple[float, float]) -> None:
    if pair[0] > pair[1]:
        raise ValueError(f"{name}: lower bound {pair[0]} exceeds upper bound {pair[1]}")


class TerrainConfig(_Frozen):
    """The heightfield: fractal (multi-octave) noise with gentle relief."""

    res_m: float = Field(1.0, gt=0)
    """Grid spacing of the heightfield."""
    relief_m: float = Field(3.0, ge=0)
    """Standard deviation of the terrain height."""
    feature_scale_m: float = Field(220.0, gt=0)
    """Wavelength of the largest hills; each further octave halves it."""
    octaves: int = Field(5, ge=1, le=10)
    """Number of noise octaves."""
    persistence: float = Field(0.4, gt=0, lt=1)
    """Amplitude ratio between successive octaves (higher: rougher terrain)."""


class TrailConfig(_Frozen):
    """The trail network: junctions joined by winding dirt trails, as a planar graph.

    The junctions are split by a straight line into a train region and an unseen region; train and
    seen-test routes drive only trails between train-region junctions, unseen-test routes only trails
    between unseen-region junctions, so no unseen-test route shares a trail with a train route.
    """

    node_spacing_m: float = Field(95.0, gt=0)
    """Minimum distance between two junctions (Poisson-disc sampling)."""
    margin_m: float = Field(25.0, ge=0)
    """Junctions keep at least this distance from the world's border."""
    max_edge_m: float = Field(230.0, gt=0)
    """Trails longer than this are dropped (unless needed to keep the network connected)."""
    extra_edge_frac: float = Field(0.55, ge=0, le=1)
    """Share of the non-spanning-tree Delaunay edges kept as trails (more: more loops)."""
    min_junction_angle_deg: float = Field(40.0, ge=0, lt=90)
    """Two trails leaving one junction keep at least this angle between them."""
    wiggle_frac: float = Field(0.07, ge=0, le=0.3)
    """Lateral meander amplitude of a trail relative to its length."""
    width_m: tuple[float, float] = (2.6, 3.6)
    """Range of trail widths (drawn per trail)."""
    unseen_frac: float = Field(0.35, gt=0, lt=1)
    """Share of the junctions in the unseen region."""

    @model_validator(mode="after")
    def _check(self) -> TrailConfig:
        _ordered("width_m", self.width_m)
        return self


class CoverConfig(_Frozen):
    """Ground cover (grass, bare soil, leaf litter) and the objects on it (trees, bushes, rocks)."""

    forest_frac: float = Field(0.4, ge=0, le=1)
    """Share of the area that is forest."""
    forest_scale_m: float = Field(160.0, gt=0)
    """Typical size of forest patches and clearings."""
    tree_spacing_m: float = Field(6.5, gt=0)
    """Mean distance between trees inside forest."""
    open_tree_prob: float = Field(0.02, ge=0, le=1)
    """Probability of a (scattered) tree per forest grid cell outside forest."""
    canopy_radius_m: tuple[float, float] = (2.6, 4.8)
    """Range of crown radii (horizontal semi-axis of the crown ellipsoid)."""
    tree_height_m: tuple[float, float] = (11.0, 22.0)
    """Range of tree heights (ground to crown top); crowns keep their bottom at least 2.5 m up."""
    trunk_radius_m: tuple[float, float] = (0.14, 0.32)
    """Range of trunk radii."""
    trunk_clearance_m: float = Field(0.8, ge=0)
    """Trunks stand at least this far outside a trail's edge; crowns may overhang the trail."""
    bush_density_per_ha: float = Field(35.0, ge=0)
    """Bushes per hectare in open land (doubled along forest edges and trail sides)."""
    bush_radius_m: tuple[float, float] = (0.5, 1.4)
    """Range of bush radii."""
    rock_density_per_ha: float = Field(12.0, ge=0)
    """Rocks per hectare."""
    rock_radius_m: tuple[float, float] = (0.25, 0.9)
    """Range of rock radii (largest horizontal semi-axis)."""
    soil_frac: float = Field(0.14, ge=0, le=1)
    """Share of open land that is bare soil."""

    @model_validator(mode="after")
    def _check(self) -> CoverConfig:
        for name in ("canopy_radius_m", "tree_height_m", "trunk_radius_m", "bush_radius_m", "rock_radius_m"):
            _ordered(name, getattr(self, name))
        if self.tree_height_m[0] < 4.0:
            raise ValueError(f"tree_height_m {self.tree_height_m}: trees need at least 4 m (a trunk below the crown)")
        return self


class AppearanceConfig(_Frozen):
    """Season and illumination of one capture (the aerial survey or the ground recording)."""

    season: Season = "summer"
    """Palette of the vegetation and soil."""
    sun_azimuth_deg: float = Field(150.0, ge=-360, le=360)
    """Direction towards the sun, counter-clockwise from east (90 = north, 180 = west)."""
    sun_elevation_deg: float = Field(50.0, gt=5, le=90)
    """Sun elevation above the horizon."""
    exposure: float = Field(1.0, gt=0)
    """Brightness gain applied before the tone curve."""
    ambient: float = Field(0.45, ge=0, le=1)
    """Share of the light that is diffuse sky light (lights shadows; lower: harder shadows)."""
    noise_std: float = Field(2.0, ge=0)
    """Std of the per-pixel sensor noise, in 8-bit levels."""


class CameraConfig(_Frozen):
    """The onboard RGB-D camera (a pinhole; depth is the z-depth along the optical axis)."""

    width_px: int = Field(256, gt=8, le=4096)
    """Image width."""
    height_px: int = Field(192, gt=8, le=4096)
    """Image height."""
    hfov_deg: float = Field(90.0, gt=10, lt=170)
    """Horizontal field of view (square pixels: fx = fy)."""
    height_m: float = Field(1.5, gt=0)
    """Height of the optical centre above the ground under the robot."""
    forward_m: float = Field(0.4, ge=-5, le=5)
    """Position of the optical centre ahead of the robot origin."""
    pitch_deg: float = Field(10.0, ge=-45, le=60)
    """Downward pitch of the optical axis."""
    max_depth_m: float = Field(60.0, gt=0)
    """Depth beyond this range is invalid (0)."""
    object_range_m: float = Field(90.0, gt=0)
    """Trees, bushes and rocks within this horizontal range are drawn as 3-D objects; beyond it the
    forest is drawn as a canopy heightfield over the terrain."""
    rate_hz: float = Field(3.0, gt=0)
    """Frame rate."""
    jpeg_quality: int = Field(90, ge=10, le=100)
    """JPEG quality of the RGB images in the bags."""


class DriveConfig(_Frozen):
    """The routes and how the robot drives them."""

    num_train: int = Field(5, ge=1)
    """Routes in the train split."""
    num_seen_test: int = Field(1, ge=0)
    """Test routes on trails that train routes drive (in a different order, direction or offset)."""
    num_unseen_test: int = Field(2, ge=0)
    """Test routes on trails that no train route drives."""
    length_m: tuple[float, float] = (500.0, 900.0)
    """Range of route lengths (drawn per route)."""
    cruise_speed_mps: tuple[float, float] = (3.0, 4.2)
    """Range of the cruise speed (drawn per route; it also wanders slowly along the route)."""
    lat_accel_mps2: float = Field(0.9, gt=0)
    """Maximum lateral acceleration: in curves v ≤ sqrt(a / |κ|)."""
    accel_mps2: float = Field(0.6, gt=0)
    """Maximum forward acceleration."""
    decel_mps2: float = Field(1.0, gt=0)
    """Maximum braking deceleration."""
    lateral_offset_m: float = Field(0.35, ge=0)
    """Std of the slowly varying lateral offset of the robot from the trail centreline."""
    max_turn_deg: float = Field(115.0, gt=0, le=180)
    """Largest change of direction a route takes at a junction."""

    @model_validator(mode="after")
    def _check(self) -> DriveConfig:
        _ordered("length_m", self.length_m)
        _ordered("cruise_speed_mps", self.cruise_speed_mps)
        return self


class OdometryConfig(_Frozen):
    """Wheel-odometry errors (drawn per route) and the dead-reckoning drift they must produce.

    Each route draws a distance scale error, a yaw-rate scale error and a heading drift per metre
    (with random signs and magnitudes in the given ranges) plus white noise; the draw is repeated
    (deterministically) until dead reckoning drifts within `drift_frac` of the distance travelled.
    """

    scale_error_frac: tuple[float, float] = (0.015, 0.04)
    """Range of |distance scale error| (e.g. a wrong wheel radius)."""
    yaw_scale_error_frac: tuple[float, float] = (0.02, 0.06)
    """Range of |yaw-rate scale error| (e.g. the effective track width of skid steering)."""
    heading_drift_rad_per_m: tuple[float, float] = (2.0e-4, 8.0e-4)
    """Range of |heading drift per metre driven| (e.g. unequal wheel radii)."""
    heading_walk_rad_per_sqrt_m: float = Field(2.0e-3, ge=0)
    """Random-walk std of the heading error per sqrt(metre)."""
    noise_frac: float = Field(0.02, ge=0)
    """Std of the white noise on each increment, relative to its magnitude."""
    drift_frac: tuple[float, float] = (0.05, 0.25)
    """Accepted range of the final dead-reckoning position error over the route length."""

    @model_validator(mode="after")
    def _check(self) -> OdometryConfig:
        for name in ("scale_error_frac", "yaw_scale_error_frac", "heading_drift_rad_per_m", "drift_frac"):
            _ordered(name, getattr(self, name))
        return self


class GpsConfig(_Frozen):
    """GPS fixes: a slowly wandering bias (first-order Gauss–Markov) plus white noise."""

    bias_sigma_m: float = Field(2.5, ge=0)
    """Stationary std of the wandering bias, per axis."""
    correlation_time_s: float = Field(30.0, gt=0)
    """Correlation time of the bias."""
    white_sigma_m: float = Field(0.8, ge=0)
    """Std of the white noise per fix, per axis."""


class WorldConfig(_Frozen):
    """Everything that determines a world, given the seed.

    The world is a rectangle whose north-west corner is at (`west_utm`, `north_utm`) in the UTM zone
    `epsg`. The defaults place it in the woods east of Pittsburgh, PA (about 40.45 N, 79.78 W, UTM 17N),
    where TartanDrive 2.0 was recorded.
    """

    name: str = "custom"
    """Name recorded in the manifest."""
    size_m: tuple[float, float] = (1000.0, 1000.0)
    """Extent (east–west, north–south)."""
    epsg: int = 32617
    """WGS 84 UTM zone of the orthophoto and all absolute poses."""
    west_utm: float = 603000.0
    """Easting of the world's west edge."""
    north_utm: float = 4479000.0
    """Northing of the world's north edge."""
    aerial_res_m_per_px: float = Field(0.3, gt=0)
    """Orthophoto resolution (also the resolution of the ground-cover rasters)."""
    terrain: TerrainConfig = TerrainConfig()
    trails: TrailConfig = TrailConfig()
    cover: CoverConfig = CoverConfig()
    aerial: AppearanceConfig = AppearanceConfig(season="late_summer", sun_azimuth_deg=145.0, sun_elevation_deg=42.0)
    """Season and illumination of the aerial survey."""
    ground: AppearanceConfig = AppearanceConfig(season="summer", sun_azimuth_deg=60.0, sun_elevation_deg=58.0)
    """Season and illumination of the ground recording."""
    camera: CameraConfig = CameraConfig()
    drive: DriveConfig = DriveConfig()
    odometry: OdometryConfig = OdometryConfig()
    gps: GpsConfig = GpsConfig()

    @model_validator(mode="after")
    def _check(self) -> WorldConfig:
        from bevpf_core.geo.utm import is_utm_epsg

        if not is_utm_epsg(self.epsg):
            raise ValueError(f"epsg: EPSG:{self.epsg} is not a WGS 84 UTM zone (326zz / 327zz)")
        if min(self.size_m) < 4 * self.trails.margin_m + self.trails.node_spacing_m:
            raise ValueError(f"size_m {self.size_m} is too small for the trail margin and junction spacing")
        return self


def _demo() -> WorldConfig:
    return WorldConfig(name="demo")


def _small() -> WorldConfig:
    return WorldConfig(
        name="small",
        size_m=(300.0, 300.0),
        trails=TrailConfig(node_spacing_m=55.0, margin_m=15.0, max_edge_m=130.0, extra_edge_frac=0.6),
        camera=CameraConfig(width_px=96, height_px=72, object_range_m=60.0, max_depth_m=40.0, rate_hz=2.0),
        drive=DriveConfig(num_train=2, num_seen_test=1, num_unseen_test=1, length_m=(110.0, 160.0)),
        odometry=OdometryConfig(heading_drift_rad_per_m=(1.0e-3, 2.5e-3)),
    )


def _canopy() -> WorldConfig:
    return WorldConfig(
        name="canopy",
        size_m=(500.0, 500.0),
        trails=TrailConfig(node_spacing_m=80.0, max_edge_m=180.0),
        cover=CoverConfig(
            forest_frac=0.85,
            tree_spacing_m=5.5,
            canopy_radius_m=(3.2, 5.2),
            tree_height_m=(14.0, 24.0),
            trunk_clearance_m=0.4,
            bush_density_per_ha=20.0,
        ),
        aerial=AppearanceConfig(season="summer", sun_azimuth_deg=135.0, sun_elevation_deg=38.0),
        ground=AppearanceConfig(season="summer", sun_azimuth_deg=70.0, sun_elevation_deg=55.0),
        drive=DriveConfig(num_train=3, num_seen_test=1, num_unseen_test=1, length_m=(350.0, 550.0)),
    )


PRESETS = {"demo": _demo, "small": _small, "canopy": _canopy}
"""Factories of the named presets."""


def preset(name: str) -> WorldConfig:
    """The `WorldConfig` of a named preset (`demo`, `small`, `canopy`).

    Raises:
        ValueError: for an unknown name, listing the known ones.
    """
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown world preset {name!r}; known: {', '.join(sorted(PRESETS))}") from None
