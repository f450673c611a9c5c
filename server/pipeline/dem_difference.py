"""Differences between surface models and their robust statistics (mean, median, NMAD, RMS)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from server.pipeline.grid import BoolArray, FloatArray

NMAD_SCALE = 1.4826


@dataclass(frozen=True)
class DiffStats:
    """Statistics of a difference over the valid cells of a region (metres)."""

    count: int
    mean: float
    median: float
    nmad: float
    rms: float
    std: float

    def as_dict(self) -> dict[str, float | int]:
        """Plain dict for JSON (NaN when empty)."""
        return asdict(self)


def nmad(values: FloatArray) -> float:
    """Normalised median absolute deviation: 1.4826 median(|v - median(v)|)."""
    if values.size == 0:
        return math.nan
    return float(NMAD_SCALE * np.median(np.abs(values - np.median(values))))


def diff_stats(diff: FloatArray, region: BoolArray | None = None) -> DiffStats:
    """Statistics of the finite cells of diff, optionally only inside region."""
    ok = np.isfinite(diff)
    if region is not None:
        ok &= region
    v = diff[ok]
    if v.size == 0:
        nan = math.nan
        return DiffStats(0, nan, nan, nan, nan, nan)
    return DiffStats(count=int(v.size), mean=float(v.mean()), median=float(np.median(v)), nmad=nmad(v),
                     rms=float(math.sqrt(float(np.mean(v * v)))), std=float(v.std()))


def vertical_difference(reference: FloatArray, model: FloatArray) -> FloatArray:
    """Change in height on the same grid: model - reference (positive = surface rose / moved outward)."""
    return np.asarray(model - reference, dtype=np.float64)


def normal_difference(reference: FloatArray, model: FloatArray, cell_size_m: tuple[float, float]) -> FloatArray:
    """Change along the reference surface normal: (model - reference) cos(slope) on the same grid.

    For a height field h(x, y) the distance from a point dz above the surface to the surface is, to first
    order, dz / sqrt(1 + |grad h|^2); this is the slope-normal difference for map-view grids and for slope-frame
    grids alike (there h is the height along the slope-frame normal).
    """
    grad_row, grad_col = np.gradient(reference, cell_size_m[1], cell_size_m[0])
    cos_slope = 1.0 / np.sqrt(1.0 + grad_col * grad_col + grad_row * grad_row)
    return np.asarray((model - reference) * cos_slope, dtype=np.float64)
