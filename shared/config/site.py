"""site.toml: one installation's cameras (calibration and exterior orientation), areas and virtual points."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated

from pydantic import Field, field_validator, model_validator

from shared.config.loader import ConfigModel
from shared.wire import ID_PATTERN

SITE_FORMAT_VERSION = 1

Point2 = tuple[float, float]
Finite = Annotated[float, Field(allow_inf_nan=False)]


class Orientation(ConfigModel):
    """Exterior orientation: projection centre in world metres, attitude in omega-phi-kappa degrees.

    The rotation is the photogrammetric M = Rx(omega) Ry(phi) Rz(kappa) taking camera axes (x right, y up,
    z backwards) to world axes (shared/geometry/rotation.py holds the conversions to OpenCV's frame).
    """

    x_m: Finite
    y_m: Finite
    z_m: Finite
    omega_deg: Finite
    phi_deg: Finite
    kappa_deg: Finite


class CameraSection(ConfigModel):
    """One camera: image size, pinhole intrinsics and Brown distortion (OpenCV convention), orientation."""

    station_id: str = Field(pattern=ID_PATTERN)
    camera_id: str = Field(default="cam", pattern=ID_PATTERN)
    width_px: int = Field(gt=0, le=100_000)
    height_px: int = Field(gt=0, le=100_000)
    pixel_size_um: float | None = Field(default=None, gt=0.0)
    fx_px: float = Field(gt=0.0, allow_inf_nan=False)
    fy_px: float = Field(gt=0.0, allow_inf_nan=False)
    cx_px: Finite
    cy_px: Finite
    k1: Finite = 0.0
    k2: Finite = 0.0
    k3: Finite = 0.0
    p1: Finite = 0.0
    p2: Finite = 0.0
    orientation: Orientation | None = None
    prism_eccentricity_m: tuple[Finite, Finite, Finite] | None = Field(
        default=None, description="prism centre minus projection centre, camera frame (seed 002 eq. 1), metres"
    )

    @model_validator(mode="after")
    def _principal_point_inside(self) -> CameraSection:
        if not (0.0 <= self.cx_px <= self.width_px and 0.0 <= self.cy_px <= self.height_px):
            raise ValueError(
                f"principal point ({self.cx_px}, {self.cy_px}) px lies outside the "
                f"{self.width_px} x {self.height_px} px image"
            )
        return self


class ImagePolygon(ConfigModel):
    """A polygon in one camera's original (distorted) pixel coordinates."""

    name: str = Field(min_length=1)
    camera: str = Field(description="key of the camera in [cameras]")
    vertices_px: list[Point2] = Field(min_length=3)


class VirtualPoint(ConfigModel):
    """A point on the slope whose displacement is followed as a time series."""

    id: str = Field(pattern=ID_PATTERN)
    zone: str | None = None
    x_m: Finite
    y_m: Finite
    z_m: Finite
    description: str = ""


class ControlPoint(ConfigModel):
    """A ground control point (e.g. a painted target) with surveyed world coordinates."""

    id: str = Field(pattern=ID_PATTERN)
    x_m: Finite
    y_m: Finite
    z_m: Finite
    description: str = ""


class SiteConfig(ConfigModel):
    """The whole site.toml."""

    format_version: int = Field(default=SITE_FORMAT_VERSION, ge=1, le=SITE_FORMAT_VERSION)
    site_id: str = Field(pattern=ID_PATTERN)
    crs_epsg: int = Field(gt=0, lt=1_000_000, description="EPSG code of the projected world CRS (metres)")
    depth_range_m: tuple[float, float] = Field(
        default=(300.0, 1000.0), description="nearest and farthest slope distance from the cameras, metres"
    )
    cameras: dict[str, CameraSection] = Field(min_length=1)
    stable_areas: list[ImagePolygon] = Field(default_factory=list)
    areas_of_interest: list[ImagePolygon] = Field(default_factory=list)
    virtual_points: list[VirtualPoint] = Field(default_factory=list)
    control_points: list[ControlPoint] = Field(
        default_factory=list, description="optional ground control points (world coordinates, metres)"
    )
    installed_utc: datetime | None = Field(
        default=None, description="when the stations were installed (UTC, e.g. 2026-04-01T00:00:00Z): ingest "
                                  "refuses pictures and telemetry dated before it; None = no lower bound")

    @field_validator("installed_utc")
    @classmethod
    def _aware_utc(cls, value: datetime | None) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None or value.utcoffset() is None:
            raise ValueError("give a UTC time with its zone, e.g. 2026-04-01T00:00:00Z")
        return value.astimezone(UTC)

    @model_validator(mode="after")
    def _polygons_name_cameras(self) -> SiteConfig:
        for polygon in [*self.stable_areas, *self.areas_of_interest]:
            if polygon.camera not in self.cameras:
                raise ValueError(
                    f"polygon '{polygon.name}' names camera '{polygon.camera}', "
                    f"which is not one of {sorted(self.cameras)}"
                )
        stations: dict[str, str] = {}
        for key, camera in self.cameras.items():
            if camera.station_id in stations:
                raise ValueError(f"cameras '{stations[camera.station_id]}' and '{key}' both name station_id "
                                 f"'{camera.station_id}': each camera has its own station (box)")
            stations[camera.station_id] = key
        near, far = self.depth_range_m
        if not 0.0 < near < far:
            raise ValueError(f"depth_range_m {self.depth_range_m}: expected 0 < near < far")
        return self
