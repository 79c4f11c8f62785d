"""Scene recipes: the typed configuration of a simulated vineyard run.

A scene YAML (``datasets/scenes/*.yaml``) holds any subset of the keys below; everything else
takes the defaults here. Unknown keys are errors. ``load_scene("default")`` finds a recipe by
name in ``datasets/scenes``; a path to a YAML file works too.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from vitrude.camera import CameraIntrinsics, CameraMount
from vitrude.config import DATASETS_DIR, load_recipe, require, resolve_recipe

CameraProfile = Literal["rgb", "noir", "noir-filter"]


@dataclass(frozen=True)
class WorldConfig:
    """Terraced rows along a hillside contour. Lengths in metres, angles in degrees.

    Terrace k holds two vine rows with the robot's alley between them; the bank up to terrace
    k + 1 rises beyond its uphill row. Rows follow the contour y = A sin(2 pi x / wavelength + phase).
    """

    n_terraces: int = 3
    row_length_m: float = 60.0
    row_spacing_m: float = 2.2
    terrace_pitch_m: float = 4.4
    bank_width_m: float = 0.9
    bank_height_m: float = 1.6
    contour_amplitude_m: float = 3.0
    contour_wavelength_m: float = 220.0
    vine_spacing_m: float = 1.2
    vine_spacing_jitter_m: float = 0.08
    vine_lateral_jitter_m: float = 0.04
    missing_vine_fraction: float = 0.06
    trunk_diameter_m: tuple[float, float] = (0.06, 0.14)
    trunk_height_m: tuple[float, float] = (0.6, 0.85)
    trunk_lean_deg_max: float = 9.0
    mast_every_n_vines: int = 5
    mast_height_m: float = 1.9
    mast_diameter_m: tuple[float, float] = (0.07, 0.11)
    canopy_bottom_m: float = 0.8
    canopy_top_m: float = 1.75
    canopy_thickness_m: float = 0.45
    # a vine's stake (tutor) beside its trunk: the fraction of vines with one, a thin rod
    # stake_offset_m along the row from the trunk's axis, either side; not a trunk in the truth
    stake_fraction: float = 0.0
    stake_diameter_m: tuple[float, float] = (0.015, 0.025)
    stake_offset_m: tuple[float, float] = (0.03, 0.08)
    stake_height_m: tuple[float, float] = (0.9, 1.3)

    def __post_init__(self) -> None:
        require(self.n_terraces >= 1, "world.n_terraces must be at least 1")
        require(self.row_length_m >= 3 * self.vine_spacing_m, "world.row_length_m is too short")
        require(
            self.terrace_pitch_m > self.row_spacing_m + self.bank_width_m + 0.4,
            "world.terrace_pitch_m must leave room for the two rows, the bank and 0.4 m",
        )
        require(0 <= self.missing_vine_fraction < 0.9, "world.missing_vine_fraction must be in [0, 0.9)")
        require(self.vine_spacing_m > 0.3, "world.vine_spacing_m must be > 0.3")
        require(self.mast_every_n_vines >= 1, "world.mast_every_n_vines must be >= 1")
        require(
            self.trunk_diameter_m[0] <= self.trunk_diameter_m[1] and self.trunk_height_m[0] <= self.trunk_height_m[1],
            "world ranges must be given as (low, high)",
        )
        require(self.canopy_bottom_m < self.canopy_top_m, "world.canopy_bottom_m must be below canopy_top_m")
        require(0.0 <= self.stake_fraction <= 1.0, "world.stake_fraction must be within 0-1")
        require(
            all(0 < lo <= hi for lo, hi in (self.stake_diameter_m, self.stake_offset_m, self.stake_height_m)),
            "world.stake_diameter_m, stake_offset_m and stake_height_m must be (low, high) with 0 < low <= high",
        )


@dataclass(frozen=True)
class RouteConfig:
    """The robot's drive: alleys in order (terrace indices), headland turns between them."""

    alleys: tuple[int, ...] = (0, 1, 2, 1)
    headland_m: float = 2.5
    start_before_row_m: float = 1.5
    speed_row_mps: float = 0.8
    speed_turn_mps: float = 0.4
    speed_jitter_mps: float = 0.12
    lateral_wander_m: float = 0.08

    def __post_init__(self) -> None:
        require(len(self.alleys) >= 1, "route.alleys must name at least one alley")
        require(
            all(a != b for a, b in zip(self.alleys, self.alleys[1:], strict=False)),
            "route.alleys: consecutive alleys must differ",
        )
        require(
            0.3 <= self.speed_turn_mps <= self.speed_row_mps <= 1.0,
            "route speeds must satisfy 0.3 <= speed_turn_mps <= speed_row_mps <= 1.0",
        )


@dataclass(frozen=True)
class OdometryConfig:
    """Wheel odometry errors: systematic scale and heading drift, random walk, slip bursts."""

    rate_hz: float = 50.0
    scale_error: float = 0.02
    yaw_scale_error: float = 0.02
    heading_drift_deg_per_min: float = 2.0
    noise_forward_m_per_sqrt_m: float = 0.01
    noise_lateral_m_per_sqrt_m: float = 0.005
    noise_yaw_rad_per_sqrt_m: float = 0.004
    slip_bursts_per_100m: float = 4.0
    slip_burst_duration_s: float = 2.0
    slip_fraction: float = 0.25

    def __post_init__(self) -> None:
        require(20.0 <= self.rate_hz <= 200.0, "odometry.rate_hz must be within 20-200 Hz")


@dataclass(frozen=True)
class CameraConfig:
    """The camera: intrinsics, mount, colour profile (as the paper's three PiCameras), JPEG."""

    rate_hz: float = 5.0
    profile: CameraProfile = "rgb"
    intrinsics: CameraIntrinsics = field(default_factory=CameraIntrinsics)
    mount: CameraMount = field(default_factory=CameraMount)
    jpeg_quality: int = 80
    compressed: bool = True
    exposure_ms: float = 10.0
    noise_sigma_dn: float = 2.5

    def __post_init__(self) -> None:
        require(0.5 <= self.rate_hz <= 60.0, "camera.rate_hz must be within 0.5-60 Hz")
        require(10 <= self.jpeg_quality <= 100, "camera.jpeg_quality must be within 10-100")


@dataclass(frozen=True)
class GnssConfig:
    """A degraded GNSS receiver: multipath bias that wanders, noise, dropouts under the hill."""

    enabled: bool = True
    rate_hz: float = 1.0
    noise_sigma_m: float = 1.2
    multipath_bias_sigma_m: float = 4.0
    bias_time_constant_s: float = 40.0
    dropout_probability_low_terrace: float = 0.45
    mean_outage_s: float = 12.0
    origin_lat_deg: float = 41.1622
    origin_lon_deg: float = -7.7878
    origin_alt_m: float = 210.0


@dataclass(frozen=True)
class RenderConfig:
    """Light and look: sun by time of day, clouds, haze, how far things are drawn."""

    time_of_day_h: float = 10.5
    cloud_cover: float = 0.4
    cloud_shadow_strength: float = 0.35
    haze_distance_m: float = 90.0
    max_range_m: float = 32.0
    motion_blur: bool = True
    vignetting: float = 0.25

    def __post_init__(self) -> None:
        require(5.0 <= self.time_of_day_h <= 20.0, "render.time_of_day_h must be within 5-20 (daylight)")
        require(0.0 <= self.cloud_cover <= 1.0, "render.cloud_cover must be within 0-1")
        require(5.0 <= self.max_range_m <= 80.0, "render.max_range_m must be within 5-80")


@dataclass(frozen=True)
class SceneConfig:
    """One simulated run: the world, the route, the sensors and the look, with its seed."""

    name: str = "default"
    seed: int = 0
    duration_s: float | None = None
    start_date: str = "2026-09-21"
    world: WorldConfig = field(default_factory=WorldConfig)
    route: RouteConfig = field(default_factory=RouteConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    gnss: GnssConfig = field(default_factory=GnssConfig)
    render: RenderConfig = field(default_factory=RenderConfig)

    def __post_init__(self) -> None:
        require(self.duration_s is None or self.duration_s > 0, "duration_s must be positive")
        n = self.world.n_terraces
        bad = [a for a in self.route.alleys if not 0 <= a < n]
        require(not bad, f"route.alleys {bad} lie outside the {n} terraces (0..{n - 1})")


def scenes_dir() -> Path:
    """The folder of the bundled scene recipes (``datasets/scenes`` beside the package)."""
    return DATASETS_DIR / "scenes"


def load_scene(name_or_path: str = "default", overrides: dict[str, Any] | None = None) -> SceneConfig:
    """Read a scene recipe, apply ``overrides`` (a nested mapping), validate everything."""
    return load_recipe(SceneConfig, resolve_recipe(name_or_path, scenes_dir(), "scene"), overrides)
