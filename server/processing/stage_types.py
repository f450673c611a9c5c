"""What a stage reads and returns: the epoch's context, its products, rotations and series values."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from server.epoch.refusals import EpochRefused
from server.epoch.results import CameraRotation
from shared.config.server import ServerConfig
from shared.config.site import SiteConfig

StabilisationOut = CameraRotation  # the rotation found for one camera, as a stage reports it

# a stage refuses the epoch for a reason in the data (fog, night, too few inliers): no retry
EpochRejected = EpochRefused


@dataclass(frozen=True)
class CaptureInfo:
    """One archived picture of the epoch."""

    capture_id: str
    station_id: str
    camera_key: str
    path: Path
    captured_at_utc: datetime
    width_px: int
    height_px: int
    sidecar: dict[str, Any]


@dataclass(frozen=True)
class ReferenceInfo:
    """The promoted reference epoch: its pictures, product folder and stage QC."""

    epoch_id: int
    captures: dict[str, CaptureInfo]
    product_dir: Path
    results: dict[str, dict[str, Any]]


@dataclass(frozen=True)
class EpochContext:
    """What a stage may read: the epoch's pictures, the site, earlier stages' QC, the reference."""

    epoch_id: int
    t_utc: datetime
    complete: bool
    captures: dict[str, CaptureInfo]
    site: SiteConfig
    config: ServerConfig
    product_dir: Path
    results: dict[str, dict[str, Any]]
    reference: ReferenceInfo | None
    attempt: int


@dataclass(frozen=True)
class ProductOut:
    """A file a stage wrote under product_dir."""

    name: str
    path: Path
    kind: str
    stats: dict[str, Any] | None = None


@dataclass(frozen=True)
class SeriesOut:
    """Displacement of one virtual point at this epoch, metres (velocity/acceleration derived by the server)."""

    point_id: str
    displacement_m: float
    zone: str | None = None
    dx_m: float | None = None
    dy_m: float | None = None
    dz_m: float | None = None


@dataclass(frozen=True)
class StageResult:
    """A stage's QC numbers (JSON-ready, readable by later stages) and what it produced."""

    qc: dict[str, Any] = field(default_factory=dict)
    products: list[ProductOut] = field(default_factory=list)
    stabilisations: list[StabilisationOut] = field(default_factory=list)
    series: list[SeriesOut] = field(default_factory=list)


StageFn = Callable[["EpochContext"], "StageResult"]
