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
from numpy.typing import NDArray

from server.pipeline.grid import BoolArray, FloatArray, ShiftSampler, shift_bilinear


@dataclass(frozen=True)
class NuthKaabParams:
    """Settings of the iteration; defaults mirror common practice (xdem 0.2.3 NuthKaab)."""

    max_iterations: int = 30
    tolerance_px: float = 0.001
    aspect_bins: int = 72
    min_bin_count: int = 5
    min_points: int = 100
    min_slope_tan: float = 1e-6
    max_points: int = 100_000  # random subsample; xdem uses 5e5. 1e5 leaves > 1000 points per aspect bin
    seed: int = 0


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
    # 1-sigma of the shift at the final iteration: from the scatter of the aspect bins' medians about the
    # fitted cosine (x, y; least-squares covariance) and of the differences about their median (z)
    sigma_x_px: float = math.nan
    sigma_y_px: float = math.nan
    sigma_z_m: float = math.nan


class CoregistrationError(ValueError):
    """The data cannot support a co-registration (no overlap, no slopes, no stable ground)."""


def slope_aspect_px(reference: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Slope tangent (height unit per pixel) and aspect psi with sin psi = gx/|g|, cos psi = -gy/|g|."""
    grad_row, grad_col = np.gradient(reference)
    slope_tan = np.hypot(grad_col, grad_row)
    aspect = np.arctan2(grad_col, -grad_row)
    return slope_tan, aspect


def _binned_cosine_fit(y: FloatArray, bounds: NDArray[np.int64], centres: FloatArray,
                       min_count: int) -> tuple[float, float]:
    """Least-squares fit of y = A cos(psi) + B sin(psi) + C to per-bin medians of y; returns (A, B)."""
    a, b, _ = _binned_cosine_fit_cov(y, bounds, centres, min_count)
    return a, b


def _binned_cosine_fit_cov(y: FloatArray, bounds: NDArray[np.int64], centres: FloatArray,
                           min_count: int) -> tuple[float, float, FloatArray]:
    """_binned_cosine_fit with the 2 x 2 covariance of (A, B) from the medians' scatter about the fit.

    ``y`` is ordered by aspect bin; bin k holds y[bounds[k]:bounds[k + 1]] and has centre ``centres[k]``.
    """
    medians, used = [], []
    for k in range(len(centres)):
        lo, hi = int(bounds[k]), int(bounds[k + 1])
        seg = y[lo:hi]
        seg = seg[np.isfinite(seg)]
        if seg.size >= min_count:
            medians.append(float(np.median(seg)))
            used.append(k)
    if len(used) < 3:
        raise CoregistrationError("too few aspect directions with data to fit the Nuth & Kääb cosine")
    c = centres[np.asarray(used)]
    design = np.column_stack([np.cos(c), np.sin(c), np.ones(len(used))])
    med = np.asarray(medians)
    coef, *_ = np.linalg.lstsq(design, med, rcond=None)
    dof = len(used) - 3
    cov = np.full((2, 2), np.nan)
    if dof > 0:
        s2 = float(np.sum((med - design @ coef) ** 2)) / dof
        cov = s2 * np.linalg.inv(design.T @ design)[:2, :2]
    return float(coef[0]), float(coef[1]), cov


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
    usable = _usable(reference, dem, slope_tan, p)
    if stable is not None:
        usable &= stable
    return _fit(reference, dem, usable, slope_tan, aspect, p, stable is not None, None)


def _usable(reference: FloatArray, dem: FloatArray, slope_tan: FloatArray, p: NuthKaabParams) -> BoolArray:
    """Cells both grids measure where the reference is not flat."""
    out: BoolArray = np.isfinite(reference) & np.isfinite(slope_tan) & (slope_tan > p.min_slope_tan) & np.isfinite(dem)
    return out


def _fit(reference: FloatArray, dem: FloatArray, usable: BoolArray, slope_tan: FloatArray, aspect: FloatArray,
         p: NuthKaabParams, masked: bool, padded: ShiftSampler | None) -> NuthKaabFit:
    """fit_nuth_kaab on the usable cells, with the reference's slope and aspect given (masked: a stable mask
    took part in usable, for the error message; padded: a sampler of dem whose padding can be shared)."""
    n_usable = int(np.count_nonzero(usable))
    if n_usable < p.min_points:
        raise CoregistrationError(
            f"only {n_usable} usable pixels (overlap of both DEMs{', stable mask' if masked else ''}"
            f", non-flat); need {p.min_points}")
    rows, cols = np.nonzero(usable)
    if n_usable > p.max_points:  # random subsample, as xdem does (subsample=5e5)
        pick = np.sort(np.random.default_rng(p.seed).choice(n_usable, p.max_points, replace=False))
        rows, cols = rows[pick], cols[pick]
    bins = np.minimum(((aspect[rows, cols] + math.pi) / (2 * math.pi) * p.aspect_bins).astype(np.int64),
                      p.aspect_bins - 1)
    order = np.argsort(bins, kind="stable")
    rows, cols, bins = rows[order], cols[order], bins[order]
    bounds = np.searchsorted(bins, np.arange(p.aspect_bins + 1))
    centres = np.asarray(-math.pi + (np.arange(p.aspect_bins) + 0.5) * (2 * math.pi / p.aspect_bins),
                         dtype=np.float64)
    ref_u, tan_u = reference[rows, cols], slope_tan[rows, cols]
    sampler = ShiftSampler(dem, rows, cols) if padded is None else padded.at(rows, cols)
    x = y = 0.0
    history: list[tuple[float, float, float]] = []
    converged = False
    points = 0
    iterations = 0
    for iterations in range(1, p.max_iterations + 1):  # noqa: B007 - final count is reported
        dh = ref_u - sampler(x, y)
        ok = np.isfinite(dh)
        points = int(np.count_nonzero(ok))
        if points < p.min_points:
            raise CoregistrationError(f"shift ({x:.1f}, {y:.1f}) px leaves only {points} overlapping pixels")
        z = float(np.median(dh[ok]))
        a_cos, b_sin = _binned_cosine_fit((dh - z) / tan_u, bounds, centres, p.min_bin_count)
        # dh = gx*dcol + gy*drow for a remaining offset (dcol, drow) = (B, -A); the DEM moves back by it.
        step_col, step_row = b_sin, -a_cos
        x -= step_col
        y -= step_row
        history.append((x, y, z))
        if math.hypot(step_col, step_row) < p.tolerance_px:
            converged = True
            break
    final = ref_u - sampler(x, y)
    z_final = float(np.nanmedian(final))
    # the shift's precision at the solution: (dcol, drow) = (B, -A), so sigma_x from var B, sigma_y from var A
    _, _, cov = _binned_cosine_fit_cov((final - z_final) / tan_u, bounds, centres, p.min_bin_count)
    ok = np.isfinite(final)
    spread = 1.4826 * float(np.median(np.abs(final[ok] - z_final))) if ok.any() else math.nan
    return NuthKaabFit(x_px=x, y_px=y, z_m=z_final, iterations=iterations, converged=converged,
                       points=points, history=tuple(history), sigma_x_px=float(math.sqrt(cov[1, 1])),
                       sigma_y_px=float(math.sqrt(cov[0, 0])),
                       sigma_z_m=1.2533 * spread / math.sqrt(max(int(ok.sum()), 1)))


def tile_spread_px(reference: FloatArray, dem: FloatArray, stable: BoolArray | None, fit: NuthKaabFit,
                   params: NuthKaabParams | None = None, tiles: int = 3) -> tuple[float, float, int]:
    """Standard error of the shift from its spread over tiles x tiles parts of the grid (x, y px; tiles used).

    A true shift moves every part of the DEM the same way; an artefact (a warp, a tilt, a band of bias) that
    Nuth & Kaab reads as a shift gives each part another one. The standard error of the mean of the parts'
    shifts (each part fitted alone from the whole fit's shift) is therefore the shift's uncertainty that the
    cosine's residuals miss. NaN with fewer than 3 parts holding enough stable cells.
    """
    p = params or NuthKaabParams()
    if reference.shape != dem.shape:
        return math.nan, math.nan, 0  # no part can be fitted
    rows, cols = reference.shape
    ests: list[tuple[float, float]] = []
    slope_tan, aspect = slope_aspect_px(reference)  # once for the parts, not once each
    usable = _usable(reference, dem, slope_tan, p)
    if stable is not None:
        usable &= stable
    padded = ShiftSampler(dem, np.zeros(0, np.int64), np.zeros(0, np.int64))  # dem padded once for all parts
    for i in range(tiles):
        for j in range(tiles):
            part = np.zeros((rows, cols), bool)
            sel = (slice(i * rows // tiles, (i + 1) * rows // tiles), slice(j * cols // tiles, (j + 1) * cols // tiles))
            part[sel] = usable[sel]
            try:
                f = _fit(reference, dem, part, slope_tan, aspect, p, True, padded)
            except CoregistrationError:
                continue
            ests.append((f.x_px, f.y_px))
    if len(ests) < 3:
        return math.nan, math.nan, len(ests)
    arr = np.asarray(ests)
    se = arr.std(axis=0, ddof=1) / math.sqrt(len(ests))
    return float(se[0]), float(se[1]), len(ests)


def apply_shift(dem: FloatArray, fit: NuthKaabFit) -> FloatArray:
    """The aligned DEM on its own grid: DEM(c - x, r - y) + z."""
    return shift_bilinear(dem, fit.x_px, fit.y_px) + fit.z_m
