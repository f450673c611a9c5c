"""Typed results of the epoch service: what each step measured, wrote and how long it took."""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from shared.config.site import SiteConfig

PRODUCT_KINDS = {".tif": "geotiff", ".png": "png", ".geojson": "geojson", ".csv": "csv", ".json": "json",
                 ".ply": "ply", ".las": "las", ".txt": "txt", ".toml": "toml"}


@dataclass(frozen=True)
class ProductFile:
    """A file the service wrote: its name relative to the epoch folder, path and kind."""

    name: str
    path: Path
    kind: str


def products_in(folder: Path, prefix: str) -> list[ProductFile]:
    """The product files of one output folder (known kinds only), named prefix/file."""
    out = []
    for path in sorted(folder.iterdir()):
        kind = PRODUCT_KINDS.get(path.suffix.lower())
        if path.is_file() and kind is not None:
            out.append(ProductFile(f"{prefix}/{path.name}", path, kind))
    return out


@dataclass(frozen=True)
class CameraRotation:
    """The box rotation of one camera since the reference picture (seed 002 sect. 3.1), degrees, and its QC."""

    camera_key: str
    omega_deg: float
    phi_deg: float
    kappa_deg: float
    inliers: int
    residual_rms_px: float
    qc: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class StabiliseResult:
    """Every camera's box rotation, and the site with the corrected orientations (written to site_file)."""

    cameras: dict[str, CameraRotation]
    site: SiteConfig
    site_file: Path
    reference_epoch_id: int | None
    products: list[ProductFile]
    timings_s: dict[str, float]

    def qc(self) -> dict[str, Any]:
        """JSON-ready QC: the model, the reference and each camera's numbers."""
        return {"model": "rotation", "reference_epoch_id": self.reference_epoch_id,
                **{k: c.qc for k, c in sorted(self.cameras.items())}, "timings_s": self.timings_s}


@dataclass(frozen=True)
class SurfaceResult:
    """The surface model of one epoch: points, coverage, QC, timings and its folder's files."""

    folder: Path
    points: int
    coverage: dict[str, float]
    qc: dict[str, Any]
    timings_s: dict[str, float]
    report: dict[str, Any]
    products: list[ProductFile]


@dataclass(frozen=True)
class PointDisplacement:
    """Displacement of one virtual point at one epoch since the reference, world E, N, Up (metres)."""

    point_id: str
    zone: str | None
    time_utc: str
    dx_m: float | None
    dy_m: float | None
    dz_m: float | None
    magnitude_m: float | None
    sigma_m: float | None
    count: int
    method: str

    def row(self) -> dict[str, Any]:
        """The series row as virtual_points.{csv,json} hold it."""
        return {"time_utc": self.time_utc, "point": self.point_id, "dx_m": self.dx_m, "dy_m": self.dy_m,
                "dz_m": self.dz_m, "magnitude_m": self.magnitude_m, "sigma_m": self.sigma_m, "count": self.count}


@dataclass(frozen=True)
class ChangeResult:
    """The comparison with the reference: QC, the report, virtual-point displacements and the products."""

    folder: Path
    qc: dict[str, Any]
    report: dict[str, Any]
    points: list[PointDisplacement]
    products: list[ProductFile]
    timings_s: dict[str, float]


@dataclass(frozen=True)
class EpochResult:
    """One epoch end to end (`slopewatch pipeline epoch`): each step's result; None where it did not run."""

    folder: Path
    time_utc: datetime | None
    stabilise: StabiliseResult | None
    surface: SurfaceResult
    change: ChangeResult | None
