"""station.toml: what one camera box does (skeleton; the station daemon extends it)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from shared.config.loader import ConfigModel
from shared.wire import ID_PATTERN

DEFAULT_STATION_CONFIG = "/etc/slopewatch/station.toml"


class Gphoto2Camera(ConfigModel):
    """A real DSLR over USB driven by libgphoto2."""

    type: Literal["gphoto2"]
    camera_id: str = Field(default="cam", pattern=ID_PATTERN)
    iso: int = Field(default=100, gt=0)
    aperture_f: float = Field(default=8.0, gt=0.0)
    shutter_s: float | None = Field(default=None, gt=0.0, description="None lets the camera choose")
    capture_timeout_s: float = Field(default=60.0, gt=0.0)


class TwinCamera(ConfigModel):
    """A simulated camera that renders pictures from the digital twin."""

    type: Literal["twin"]
    camera_id: str = Field(default="cam", pattern=ID_PATTERN)
    twin_dir: str = Field(description="folder written by `slopewatch twin render`")
    camera: str = Field(description="camera key in the twin's site.toml (e.g. left)")


class StationConfig(ConfigModel):
    """The whole station.toml."""

    station_id: str = Field(pattern=ID_PATTERN)
    camera: Gphoto2Camera | TwinCamera = Field(discriminator="type")
    spool_dir: str = Field(default="/var/spool/slopewatch")
    log_level: Literal["debug", "info", "warning", "error"] = "info"
