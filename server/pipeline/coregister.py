"""Stable-area co-registration of a DEM to a reference on one grid: fit, apply, before/after statistics."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from server.pipeline.dem_difference import DiffStats, diff_stats
from server.pipeline.grid import BoolArray, FloatArray, GridGeometry
from server.pipeline.nuth_kaab import CoregistrationError, NuthKaabFit, NuthKaabParams, apply_shift, fit_nuth_kaab

__all__ = ["CoregistrationError", "CoregistrationResult", "coregister_dem"]


@dataclass(frozen=True)
class CoregistrationResult:
    """The fitted shift (pixels and metres), the aligned DEM and REF - DEM statistics before and after."""

    fit: NuthKaabFit
    shift_m: tuple[float, float, float]
    aligned: FloatArray
    before: DiffStats
    after: DiffStats
    before_stable: DiffStats | None
    after_stable: DiffStats | None

    def report(self) -> dict[str, Any]:
        """JSON-ready summary (see `slopewatch pipeline coregister`)."""
        out: dict[str, Any] = {
            "method": "nuth_kaab_2011",
            "shift_px": {"x": self.fit.x_px, "y": self.fit.y_px},
            "shift_m": {"x": self.shift_m[0], "y": self.shift_m[1], "z": self.shift_m[2]},
            "iterations": self.fit.iterations,
            "converged": self.fit.converged,
            "points": self.fit.points,
            "before": self.before.as_dict(),
            "after": self.after.as_dict(),
        }
        if self.before_stable is not None and self.after_stable is not None:
            out["before_stable"] = self.before_stable.as_dict()
            out["after_stable"] = self.after_stable.as_dict()
        return out


def coregister_dem(
    reference: FloatArray,
    dem: FloatArray,
    geometry: GridGeometry,
    stable: BoolArray | None = None,
    params: NuthKaabParams | None = None,
) -> CoregistrationResult:
    """Align dem to reference (both on the dem's grid) with Nuth & Kääb on stable ground (all if None)."""
    if not np.isfinite(dem).any():
        raise CoregistrationError("the DEM has no valid cells (all nodata)")
    if not np.isfinite(reference).any():
        raise CoregistrationError("the reference has no valid cells over the DEM (no overlap or all nodata)")
    overlap = np.isfinite(reference) & np.isfinite(dem)
    if not overlap.any():
        raise CoregistrationError("the reference and the DEM do not overlap")
    if stable is not None and not (stable & overlap).any():
        raise CoregistrationError("no stable area left inside the overlap of the two DEMs")
    fit = fit_nuth_kaab(reference, dem, stable, params)
    east, north = geometry.pixel_offset_to_metres(fit.x_px, fit.y_px)
    aligned = apply_shift(dem, fit)
    before = diff_stats(reference - dem)
    after = diff_stats(reference - aligned)
    b_st = diff_stats(reference - dem, stable) if stable is not None else None
    a_st = diff_stats(reference - aligned, stable) if stable is not None else None
    return CoregistrationResult(fit=fit, shift_m=(east, north, fit.z_m), aligned=aligned, before=before,
                                after=after, before_stable=b_st, after_stable=a_st)
