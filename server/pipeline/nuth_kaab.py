"""Nuth & Kääb (2011) co-registration of a DEM to a reference DEM on the same grid.

The horizontal misalignment s of a DEM shows in the elevation difference dh = REF - DEM as a cosine of
the terrain aspect psi scaled by the slope tangent:  dh / tan(alpha) = a cos(b - psi) + c
(Nuth & Kääb 2011, eq. 3). The fit is linear in (a cos b, a sin b, c); it is solved on the median of
dh / tan(alpha) in aspect bins, the DEM is re-sampled with the accumulated shift, and the step repeats
until the increment is below a tolerance (in pixels). Slope and aspect come from the reference, in pixel
units, so the method is indifferent to the CRS unit (degrees or metres).

Convention: shift (x, y) in pixels means DEM(col c, row r) shows the terrain of REF(c + x, r + y);
z in metres is what to add to the DEM. The aligned DEM is DEM(c - x, r - y) + z on the same grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from server.pipeline.grid import BoolArray, FloatArray, shift_bilinear


@dataclass(frozen=True)
class NuthKaabParams:
    """Settings of the iteration; defaults mirror common practice (xdem 0.2.3 NuthKaab)."""

    max_iterations: int = 30
    tolerance_px: float = 0.001
    aspect_bins: int = 72
    min_bin_count: int = 5
    min_points: int = 100
    min_slope_tan: float = 1e-6


@dataclass(frozen=True)
class NuthKaabFit:
    """Fitted shift: pixels (x, y) in the DEM grid, z in metres; plus the iteration history."""

    x_px: float
    y_px: float
    z_m: float
    iterations: int
    converged: bool
    points: int
    history: tuple[tuple[float, float, float], ...] = field(default_factory=tuple)


class CoregistrationError(ValueError):
    """The data cannot support a co-registration (no overlap, no slopes, no stable ground)."""


def slope_aspect_px(reference: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Slope tangent (height unit per pixel) and aspect psi with sin psi = gx/|g|, cos psi = -gy/|g|."""
    grad_row, grad_col = np.gradient(reference)
    slope_tan = np.hypot(grad_col, grad_row)
    aspect = np.arctan2(grad_col, -grad_row)
    return slope_tan, aspect


def _binned_cosine_fit(y: FloatArray, aspect: FloatArray, bins: int, min_count: int) -> tuple[float, float]:
    """Least-squares fit of y = A cos(psi) + B sin(psi) + C to per-bin medians of y; returns (A, B)."""
    index = np.minimum(((aspect + math.pi) / (2 * math.pi) * bins).astype(np.int64), bins - 1)
    order = np.lexsort((y, index))
    idx_sorted, y_sorted = index[order], y[order]
    starts = np.searchsorted(idx_sorted, np.arange(bins), side="left")
    ends = np.searchsorted(idx_sorted, np.arange(bins), side="right")
    counts = ends - starts
    used = counts >= min_count
    if np.count_nonzero(used) < 3:
        raise CoregistrationError("too few aspect directions with data to fit the Nuth & Kääb cosine")
    mid_lo = starts + (counts - 1) // 2
    mid_hi = starts + counts // 2
    medians = 0.5 * (y_sorted[np.minimum(mid_lo, len(y) - 1)] + y_sorted[np.minimum(mid_hi, len(y) - 1)])
    centres = -math.pi + (np.arange(bins) + 0.5) * (2 * math.pi / bins)
    design = np.column_stack([np.cos(centres[used]), np.sin(centres[used]), np.ones(np.count_nonzero(used))])
    coef, *_ = np.linalg.lstsq(design, medians[used], rcond=None)
    return float(coef[0]), float(coef[1])


def fit_nuth_kaab(
    reference: FloatArray,
    dem: FloatArray,
    stable: BoolArray | None = None,
    params: NuthKaabParams | None = None,
) -> NuthKaabFit:
    """Estimate the shift that aligns dem to reference (same grid, NaN = nodata); see module docstring."""
    p = params or NuthKaabParams()
    if reference.shape != dem.shape:
        raise CoregistrationError(f"grids differ in shape: {reference.shape} vs {dem.shape}")
    slope_tan, aspect = slope_aspect_px(reference)
    usable = np.isfinite(reference) & np.isfinite(slope_tan) & (slope_tan > p.min_slope_tan)
    if stable is not None:
        usable &= stable
    if np.count_nonzero(usable & np.isfinite(dem)) < p.min_points:
        raise CoregistrationError(
            f"only {int(np.count_nonzero(usable & np.isfinite(dem)))} usable pixels (overlap of both DEMs"
            f"{', stable mask' if stable is not None else ''}, non-flat); need {p.min_points}")
    ref_u, tan_u, asp_u = reference[usable], slope_tan[usable], aspect[usable]
    x = y = 0.0
    history: list[tuple[float, float, float]] = []
    converged = False
    points = 0
    iterations = 0
    for iterations in range(1, p.max_iterations + 1):  # noqa: B007 - final count is reported
        shifted = shift_bilinear(dem, x, y)[usable]
        dh = ref_u - shifted
        ok = np.isfinite(dh)
        points = int(np.count_nonzero(ok))
        if points < p.min_points:
            raise CoregistrationError(f"shift ({x:.1f}, {y:.1f}) px leaves only {points} overlapping pixels")
        dh_ok = dh[ok]
        z = float(np.median(dh_ok))
        a_cos, b_sin = _binned_cosine_fit((dh_ok - z) / tan_u[ok], asp_u[ok], p.aspect_bins, p.min_bin_count)
        # dh = gx*dcol + gy*drow for a remaining offset (dcol, drow) = (B, -A); the DEM moves back by it.
        step_col, step_row = b_sin, -a_cos
        x -= step_col
        y -= step_row
        history.append((x, y, z))
        if math.hypot(step_col, step_row) < p.tolerance_px:
            converged = True
            break
    final = ref_u - shift_bilinear(dem, x, y)[usable]
    z_final = float(np.nanmedian(final))
    return NuthKaabFit(x_px=x, y_px=y, z_m=z_final, iterations=iterations, converged=converged,
                       points=points, history=tuple(history))


def apply_shift(dem: FloatArray, fit: NuthKaabFit) -> FloatArray:
    """The aligned DEM on its own grid: DEM(c - x, r - y) + z."""
    return shift_bilinear(dem, fit.x_px, fit.y_px) + fit.z_m
