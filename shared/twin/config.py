"""What a twin scene is made of: every parameter, with units, and the named scenarios.

Defaults follow seed 002 sect. 2.2 (two 21 MP full-frame DSLRs with 50 mm lenses, boxes ~150 m apart at
slightly different heights, 500-650 m from the slope, slightly convergent) and sect. 3.2 (attitude noise
sigma omega 0.004, phi 0.0022, kappa 0.007 deg, occasional larger box rotations).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from shared.config.loader import ConfigModel

TWIN_FORMAT_VERSION = 1

SCENARIOS = ("saxe", "stable", "fog", "snow", "jump")
LAYOUTS = ("saxe", "flank")
Weather = Literal["clear", "fog", "snow"]
History = Literal["linear", "accelerating", "creep-surge"]
Light = Literal["noon", "morning", "afternoon", "alternating"]
Palette = Literal["alpine", "moraine"]
Layout = Literal["saxe", "flank"]


class CameraSpec(ConfigModel):
    """One camera body and lens (full-resolution values; the render scale is applied on top)."""

    width_px: int = Field(default=5616, gt=0)
    height_px: int = Field(default=3744, gt=0)
    pixel_size_um: float = Field(default=6.41, gt=0.0)
    focal_mm: float = Field(default=50.0, gt=0.0)
    principal_offset_px: tuple[float, float] = (0.0, 0.0)
    k1: float = -0.04
    k2: float = 0.08
    k3: float = 0.0
    p1: float = 2e-5
    p2: float = -1e-5


class Lobe(ConfigModel):
    """A landslide lobe: an ellipse in the slope frame with a smooth (cosine) margin, moving downslope."""

    centre_u_m: float = 0.0
    centre_v_m: float = 10.0
    half_length_u_m: float = Field(default=70.0, gt=0.0, description="half width along strike, metres")
    half_length_v_m: float = Field(default=85.0, gt=0.0, description="half length down the dip, metres")
    margin_m: float = Field(default=25.0, gt=0.0, description="width of the cosine taper at the edge, metres")
    direction_deg: float = Field(default=8.0, description="motion azimuth in the slope plane from +Ye, deg")
    plunge_deg: float = Field(default=6.0, description="motion dips into the slope by this angle, degrees")
    total_m: float = Field(default=1.5, ge=0.0, le=20.0, description="displacement at the last epoch")
    history: History = "accelerating"


class TwinConfig(ConfigModel):
    """All parameters of one twin run (written to DIR/twin.json; the same config renders the same bytes)."""

    format_version: int = Field(default=TWIN_FORMAT_VERSION, ge=1, le=TWIN_FORMAT_VERSION)
    scenario: str = "saxe"
    layout: Layout = Field(default="saxe", description="the named layout the geometry came from (LAYOUTS)")
    seed: int = Field(default=0, ge=0, lt=2**63)
    epochs: int = Field(default=4, ge=1, le=9999)
    scale: float = Field(default=0.25, gt=0.0, le=1.0, description="image size relative to 5616 x 3744")
    site_id: str = "twin"
    crs_epsg: int = 32632
    origin_m: tuple[float, float, float] = (343_800.0, 5_076_300.0, 1_850.0)
    # slope
    inclination_deg: float = Field(default=40.0, ge=30.0, le=60.0)
    facing_azimuth_deg: float = Field(default=160.0, description="direction the slope faces, from north")
    slope_size_m: tuple[float, float] = (300.0, 200.0)
    relief_scale: float = Field(default=1.0, ge=0.0, le=3.0, description="multiplies every relief amplitude")
    boulders_per_100m2: float = Field(default=0.67, ge=0.0, le=10.0)
    roughness_m: float = Field(default=0.35, ge=0.0, le=5.0, description="relief at 1.5-25 m wavelengths")
    # stations
    camera: CameraSpec = Field(default_factory=CameraSpec)
    distance_m: float = Field(default=570.0, gt=100.0, description="horizontal distance cameras-slope centre")
    view_azimuth_deg: float = Field(default=0.0, ge=-70.0, le=70.0,
                                    description="azimuth of the stations seen from the slope centre, relative to "
                                                "the direction the slope faces (clockwise from above), degrees")
    baseline_m: float = Field(default=150.0, gt=0.0)
    camera_height_m: float = Field(default=-30.0, description="left box height above the slope centre, metres")
    right_height_offset_m: float = Field(default=-15.0, description="right box height minus left box height")
    # time
    start_utc: str = "2026-05-04T10:00:00.000Z"
    interval_h: float = Field(default=24.0, gt=0.0)
    time_jitter_s: float = Field(default=0.2, ge=0.0, le=60.0, description="max camera time offset")
    # motion
    lobes: list[Lobe] = Field(default_factory=lambda: [Lobe()])
    # box rotations (OpenCV camera frame, degrees)
    rotation_sigma_deg: tuple[float, float, float] = (0.004, 0.0022, 0.007)
    jump_probability: float = Field(default=0.03, ge=0.0, le=1.0, description="per epoch and camera")
    jump_range_deg: tuple[float, float] = (0.02, 0.2)
    forced_jumps: list[tuple[int, str, float, float, float]] = Field(
        default_factory=list, description="(epoch, camera key, omega, phi, kappa deg) persistent jumps"
    )
    # imaging
    weather: Weather = "clear"
    weather_from_epoch: int = Field(default=1, ge=0, description="epochs before this one are clear")
    fog_visibility_m: float = Field(default=350.0, gt=0.0)
    light: Light = "noon"
    sun_azimuth_deg: float | None = Field(default=None, description="overrides the light's sun azimuth, degrees")
    sun_elevation_deg: float | None = Field(default=None, ge=2.0, le=85.0,
                                            description="overrides the light's sun elevation, degrees")
    cast_shadows: bool = Field(default=False, description="relief casts shadows (horizon test on the height grid)")
    palette: Palette = "alpine"
    tone_contrast: float = Field(default=0.18, ge=0.0, le=0.6, description="albedo tone variation (1-30 m), std")
    detail_contrast: tuple[float, float] = Field(default=(0.22, 0.16),
                                                 description="luminance detail amplitude: medium, fine tile")
    exposure_sigma: float = Field(default=0.04, ge=0.0, le=0.5)
    noise_dn: float = Field(default=1.2, ge=0.0, le=50.0, description="sensor noise sigma, 8-bit levels")
    jpeg_quality: int = Field(default=92, ge=30, le=100)
    vegetation_change: float = Field(default=0.08, ge=0.0, le=1.0)
    control_targets: int = Field(default=6, ge=0, le=50, description="painted targets on stable ground")
    truth_cell_m: float = Field(default=2.0, gt=0.1, le=50.0, description="truth grid spacing, metres")


def apply_layout(cfg: TwinConfig, layout: str) -> TwinConfig:
    """Set the geometry, light and ground of a named layout on a config (README: "Layouts").

    saxe: the defaults (seed 002's stations, head-on below a 40 deg slope, noon sun). flank: the stations on
    the slope's other flank and above it, the 45 deg slope seen 40 deg from the side (disparity changing along
    the image rows), the right box higher, a low sun casting shadows, and moraine ground of other texture
    statistics, with its lobe elsewhere on the slope moving another way.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout '{layout}': expected one of {', '.join(LAYOUTS)}")
    if layout == "flank":
        cfg.layout = "flank"
        cfg.inclination_deg = 45.0
        cfg.facing_azimuth_deg = 250.0
        cfg.view_azimuth_deg = -40.0
        cfg.distance_m = 480.0
        cfg.baseline_m = 120.0
        cfg.camera_height_m = 50.0
        cfg.right_height_offset_m = 10.0
        cfg.origin_m = (612_400.0, 5_102_900.0, 2_340.0)
        cfg.relief_scale = 1.2
        cfg.roughness_m = 0.55
        cfg.boulders_per_100m2 = 1.4
        cfg.sun_azimuth_deg = 175.0
        cfg.sun_elevation_deg = 14.0
        cfg.cast_shadows = True
        cfg.palette = "moraine"
        cfg.tone_contrast = 0.3
        cfg.detail_contrast = (0.3, 0.09)
        cfg.lobes = [Lobe(centre_u_m=-35.0, centre_v_m=-5.0, half_length_u_m=55.0, half_length_v_m=75.0,
                          margin_m=20.0, direction_deg=-18.0, plunge_deg=10.0, total_m=1.2, history="linear")]
    return cfg


def scenario_config(name: str, seed: int = 0, epochs: int = 4, scale: float = 0.25,
                    layout: str = "saxe") -> TwinConfig:
    """The config of a named scenario (saxe, stable, fog, snow, jump) in a named layout (saxe, flank)."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario '{name}': expected one of {', '.join(SCENARIOS)}")
    cfg = apply_layout(TwinConfig(scenario=name, seed=seed, epochs=epochs, scale=scale), layout)
    if name == "stable":
        cfg.lobes = []
        cfg.jump_probability = 0.0
        cfg.vegetation_change = 0.0
    elif name == "fog":
        cfg.weather = "fog"
    elif name == "snow":
        cfg.weather = "snow"
    elif name == "jump":
        epoch = max(1, epochs // 2)
        cfg.forced_jumps = [(epoch, "left", 0.06, -0.15, 0.12), (epoch, "right", -0.04, 0.08, -0.2)]
    return cfg
