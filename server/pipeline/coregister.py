"""Stable-area co-registration of a DEM to a reference on one grid: fit, apply, before/after statistics.

Issue #29.2: a DEM artefact (a warp, a tilt, a band of bias) reads as a Nuth & Kaab shift. The fitted shift is
applied only when it is significant against its own uncertainty (the larger of the cosine fit's residual sigma
and the standard error of the shifts fitted on 3 x 3 parts of the grid, nuth_kaab.tile_spread_px): horizontally when
(x / sigma_x)^2 + (y / sigma_y)^2 exceeds significance_z^2, vertically when |z| > significance_z sigma_z. The
report gives the estimate, its sigma and the decision; `fit` is what was applied (zeros where not significant).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from server.pipeline.dem_difference import DiffStats, diff_stats
from server.pipeline.grid import BoolArray, FloatArray, GridGeometry, shift_bilinear
from server.pipeline.nuth_kaab import (
    CoregistrationError,
    NuthKaabFit,
    NuthKaabParams,
    apply_shift,
    fit_nuth_kaab,
    tile_spread_px,
)

__all__ = ["CoregistrationError", "CoregistrationResult", "coregister_dem", "ortho_agreement", "ortho_shift_px"]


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
    estimated: NuthKaabFit | None = None  # the fit before the significance test (None: the same as fit)
    horizontal_applied: bool = True
    vertical_applied: bool = True
    horizontal_reason: str = "applied"
    ortho_check: dict[str, Any] | None = None  # ortho_agreement with the shift (None: no orthoimages given)

    def significance(self) -> dict[str, Any]:
        """The estimated shift, its 1-sigma and what was applied."""
        return _significance(self)

    def report(self) -> dict[str, Any]:
        """JSON-ready summary (see `slopewatch pipeline coregister`)."""
        out: dict[str, Any] = {
            "method": "nuth_kaab_2011",
            "shift_px": {"x": self.fit.x_px, "y": self.fit.y_px},
            "shift_m": {"x": self.shift_m[0], "y": self.shift_m[1], "z": self.shift_m[2]},
            "iterations": self.fit.iterations,
            "converged": self.fit.converged,
            "points": self.fit.points,
            "significance": self.significance(),
            "before": self.before.as_dict(),
            "after": self.after.as_dict(),
        }
        if self.before_stable is not None and self.after_stable is not None:
            out["before_stable"] = self.before_stable.as_dict()
            out["after_stable"] = self.after_stable.as_dict()
        return out


SIGNIFICANCE_Z = 3.0


def _finite(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _significance(self: CoregistrationResult) -> dict[str, Any]:
    """The estimated shift, its 1-sigma and what was applied (issue #29.2)."""
    est = self.estimated or self.fit
    return {"estimated_px": {"x": est.x_px, "y": est.y_px}, "estimated_z_m": est.z_m,
            "sigma_px": {"x": _finite(est.sigma_x_px), "y": _finite(est.sigma_y_px)},
            "sigma_z_m": _finite(est.sigma_z_m),
            "horizontal": self.horizontal_reason,
            "vertical": "applied" if self.vertical_applied else "not significant: not applied"}


def significant_shift(fit: NuthKaabFit, z: float = SIGNIFICANCE_Z) -> tuple[bool, bool]:
    """(horizontal, vertical): is each part of the fitted shift beyond z of its own sigma."""
    sx, sy = fit.sigma_x_px, fit.sigma_y_px
    if math.isfinite(sx) and math.isfinite(sy) and sx > 0 and sy > 0:
        horizontal = (fit.x_px / sx) ** 2 + (fit.y_px / sy) ** 2 > z * z
    else:
        horizontal = False  # no precision: no evidence for a shift
    vertical = math.isfinite(fit.sigma_z_m) and abs(fit.z_m) > z * fit.sigma_z_m
    return bool(horizontal), bool(vertical)


def coregister_dem(
    reference: FloatArray,
    dem: FloatArray,
    geometry: GridGeometry,
    stable: BoolArray | None = None,
    params: NuthKaabParams | None = None,
    significance_z: float | None = SIGNIFICANCE_Z,
    orthos: tuple[FloatArray, FloatArray] | None = None,
) -> CoregistrationResult:
    """Align dem to reference (both on the dem's grid) with Nuth & Kääb on stable ground (all if None).

    significance_z None applies the fitted shift whatever its precision (the behaviour before issue #29.2).
    orthos (reference, epoch orthoimages on the grid): their own stable-ground shift is checked against the DEM's
    (ortho_check: may the orthoimage move with it?), and a shift the DEM alone cannot show is applied when they
    agree on it and their own shift is significant (an independent measurement of the same offset).
    """
    if not np.isfinite(dem).any():
        raise CoregistrationError("the DEM has no valid cells (all nodata)")
    if not np.isfinite(reference).any():
        raise CoregistrationError("the reference has no valid cells over the DEM (no overlap or all nodata)")
    overlap = np.isfinite(reference) & np.isfinite(dem)
    if not overlap.any():
        raise CoregistrationError("the reference and the DEM do not overlap")
    if stable is not None and not (stable & overlap).any():
        raise CoregistrationError("no stable area left inside the overlap of the two DEMs")
    estimated = fit_nuth_kaab(reference, dem, stable, params)
    if significance_z is not None:
        # the shift's uncertainty: the cosine's residuals or its spread over parts of the grid, the larger
        tx, ty, _ = tile_spread_px(reference, dem, stable, estimated, params)
        estimated = replace(estimated, sigma_x_px=float(np.fmax(estimated.sigma_x_px, tx)),
                            sigma_y_px=float(np.fmax(estimated.sigma_y_px, ty)))
    horizontal, vertical = (True, True) if significance_z is None else significant_shift(estimated, significance_z)
    reason = "applied" if significance_z is None else ("applied: significant" if horizontal else
                                                         "not significant: not applied")
    check = None
    if orthos is not None and significance_z is not None and (estimated.x_px or estimated.y_px):
        st = np.ones(reference.shape, bool) if stable is None else stable
        check = ortho_agreement(orthos[0], orthos[1], st, estimated)
        o = check.get("ortho_shift_px")
        o_sig = check.get("ortho_sigma_px", math.nan)
        ortho_significant = (isinstance(o, dict) and o_sig > 0
                             and math.hypot(o["x"], o["y"]) > significance_z * o_sig)
        if not horizontal and check["agrees"] and ortho_significant:
            horizontal, reason = True, "applied: the orthoimages' own stable-ground shift agrees and is significant"
    fit = replace(estimated, x_px=estimated.x_px if horizontal else 0.0, y_px=estimated.y_px if horizontal else 0.0,
                  z_m=estimated.z_m if vertical else 0.0)
    east, north = geometry.pixel_offset_to_metres(fit.x_px, fit.y_px)
    aligned = apply_shift(dem, fit)
    before = diff_stats(reference - dem)
    after = diff_stats(reference - aligned)
    b_st = diff_stats(reference - dem, stable) if stable is not None else None
    a_st = diff_stats(reference - aligned, stable) if stable is not None else None
    return CoregistrationResult(fit=fit, shift_m=(east, north, fit.z_m), aligned=aligned, before=before,
                                after=after, before_stable=b_st, after_stable=a_st, estimated=estimated,
                                horizontal_applied=horizontal, vertical_applied=vertical, horizontal_reason=reason,
                                ortho_check=check if horizontal else None)


def ortho_shift_px(reference: FloatArray, image: FloatArray, stable: BoolArray,
                   iterations: int = 10) -> tuple[float, float, float]:
    """Translation (x, y px; image(c - x, r - y) matches reference) of two orthoimages on stable cells, and its
    1-sigma (px): Gauss-Newton on the grey values with a brightness offset and gain, from zero."""
    x = y = 0.0
    sigma = math.nan
    for _ in range(iterations):
        w = shift_bilinear(image, x, y)
        grads = np.gradient(w)
        gy, gx = np.asarray(grads[0], float), np.asarray(grads[1], float)
        ok = stable & np.isfinite(reference) & np.isfinite(w) & np.isfinite(gx) & np.isfinite(gy)
        if np.count_nonzero(ok) < 50:
            return math.nan, math.nan, math.nan
        r, a, b = reference[ok], w[ok], np.ones(int(ok.sum()))
        design = np.column_stack([-gx[ok], -gy[ok], a, b])  # d w / d x = -gx; gain and offset
        coef, *_ = np.linalg.lstsq(design, r - a, rcond=None)
        res = r - a - design @ coef
        cov = np.asarray(np.linalg.pinv(design.T @ design)) * (float(np.sum(res * res)) / max(len(r) - 4, 1))
        sigma = float(math.sqrt(max(cov[0, 0], cov[1, 1])))
        x, y = x + float(coef[0]), y + float(coef[1])
        if math.hypot(float(coef[0]), float(coef[1])) < 1e-3:
            break
    return x, y, sigma


def ortho_agreement(reference_ortho: FloatArray, epoch_ortho: FloatArray, stable: BoolArray, fit: NuthKaabFit,
                    tolerance_px: float = 0.05) -> dict[str, Any]:
    """Does the orthoimages' own stable-ground shift agree with the DEM-derived one (issue #29.2)?

    The orthoimage is moved by the DEM's shift only when it does: within max(tolerance_px, 3 sigma) of it,
    sigma the two shifts' combined 1-sigma (the DEM's from fit.sigma_*).
    """
    x, y, sigma = ortho_shift_px(np.asarray(reference_ortho, float), np.asarray(epoch_ortho, float), stable)
    dem = (fit.x_px, fit.y_px)
    if not math.isfinite(x):
        return {"ortho_shift_px": None, "dem_shift_px": {"x": dem[0], "y": dem[1]}, "agrees": False,
                "decision": "orthoimage not moved: too few stable cells with texture to check the shift"}
    gap = math.hypot(x - dem[0], y - dem[1])
    s_dem = math.hypot(*(v if math.isfinite(v) else 0.0 for v in (fit.sigma_x_px, fit.sigma_y_px)))
    limit = max(tolerance_px, 3.0 * math.hypot(sigma, s_dem))
    agrees = gap <= limit
    return {"ortho_shift_px": {"x": x, "y": y}, "ortho_sigma_px": sigma, "dem_shift_px": {"x": dem[0], "y": dem[1]},
            "difference_px": gap, "limit_px": limit, "agrees": agrees,
            "decision": "orthoimage moved with the DEM" if agrees else
            "orthoimage not moved: its own stable-ground shift disagrees with the DEM's"}
