"""Aggregating displacement vectors: cubic deformation surface (seed 000 eq. 18) and grid medians (seed 001).

eq. 18: F(X, Y, Z) = sum_{s<=3} sum_{i+j<=s} a_(i,j,s-i-j) X^i Y^j Z^(s-i-j), fitted per displacement
component to the vectors' start points (coordinates centred and scaled for conditioning), robustly
(iteratively dropping vectors beyond ``reject_k`` NMADs of the residuals). Seed 001 sect. 4.2 aggregates
vectors to the median of each 2 x 2 m cell; `grid_medians` does that for the three components and |dF|.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from server.pipeline.dem_difference import NMAD_SCALE
from server.pipeline.grid import BoolArray, FloatArray

_EXPONENTS = tuple((i, j, s - i - j) for s in range(4) for i in range(s + 1) for j in range(s - i + 1))


@dataclass(frozen=True)
class CubicField:
    """A fitted eq. 18 surface per component: coefficients (20, k) over normalised (X, Y, Z)."""

    centre_m: tuple[float, float, float]
    scale_m: float
    coefficients: FloatArray
    inliers: BoolArray
    rms_m: FloatArray

    def evaluate(self, points_m: FloatArray) -> FloatArray:
        """Field values (N, k) at (N, 3) points."""
        return np.asarray(_design(points_m, self.centre_m, self.scale_m) @ self.coefficients, dtype=np.float64)


def _design(points_m: FloatArray, centre: tuple[float, float, float], scale: float) -> FloatArray:
    x = (points_m - np.asarray(centre)) / scale
    return np.stack([x[:, 0] ** i * x[:, 1] ** j * x[:, 2] ** k for i, j, k in _EXPONENTS], axis=1)


def fit_cubic_field(points_m: FloatArray, values: FloatArray, reject_k: float = 3.0, rounds: int = 5,
                    ridge: float = 1e-6) -> CubicField:
    """Robust least-squares eq. 18 fit of values (N, k) at points (N, 3)."""
    if len(points_m) < len(_EXPONENTS):
        raise ValueError(f"the cubic field needs at least {len(_EXPONENTS)} vectors, got {len(points_m)}")
    centre = tuple(float(v) for v in points_m.mean(axis=0))
    c3 = (centre[0], centre[1], centre[2])
    scale = float(max(np.max(np.abs(points_m - np.asarray(c3))), 1e-9))
    a = _design(points_m, c3, scale)
    vals = values.reshape(len(values), -1)
    inl = np.ones(len(points_m), dtype=bool)
    coef: FloatArray = np.zeros((a.shape[1], vals.shape[1]))
    for _ in range(rounds):
        aa = a[inl]
        normal = aa.T @ aa + ridge * len(aa) * np.eye(a.shape[1])
        coef = np.asarray(np.linalg.solve(normal, aa.T @ vals[inl]), dtype=np.float64)
        res = np.linalg.norm(vals - a @ coef, axis=1)
        med = float(np.median(res[inl]))
        spread = NMAD_SCALE * float(np.median(np.abs(res[inl] - med)))
        new = res <= med + reject_k * max(spread, 1e-9)
        if new.sum() < len(_EXPONENTS) or np.array_equal(new, inl):
            break
        inl = new
    rms = np.sqrt(np.mean((vals[inl] - a[inl] @ coef) ** 2, axis=0))
    return CubicField(centre_m=c3, scale_m=scale, coefficients=coef, inliers=inl, rms_m=rms)


@dataclass(frozen=True)
class DisplacementGrid:
    """Per-cell medians: components (3, rows, cols) and magnitude, vector count; transform of the grid."""

    components_m: FloatArray
    magnitude_m: FloatArray
    count: NDArray[np.int64]
    transform: tuple[float, float, float, float, float, float]


def grid_medians(start_m: FloatArray, delta_m: FloatArray, x0_m: float, y0_m: float, cell_m: float,
                 shape: tuple[int, int], min_count: int = 1, rows_increase_y: bool = False) -> DisplacementGrid:
    """Median dx, dy, dz, |d| of the vectors starting in each cell of a grid with corner (x0, y0).

    North-up (rows run towards -y) by default; ``rows_increase_y`` for slope-frame grids (rows down the dip).
    """
    rows, cols = shape
    c = np.floor((start_m[:, 0] - x0_m) / cell_m).astype(np.int64)
    r = np.floor(((start_m[:, 1] - y0_m) if rows_increase_y else (y0_m - start_m[:, 1])) / cell_m).astype(np.int64)
    ok = (c >= 0) & (c < cols) & (r >= 0) & (r < rows) & np.all(np.isfinite(delta_m), axis=1)
    key = r[ok] * cols + c[ok]
    vals = np.column_stack([delta_m[ok], np.linalg.norm(delta_m[ok], axis=1)])
    out = np.full((4, rows * cols), np.nan)
    count = np.zeros(rows * cols, dtype=np.int64)
    if key.size:
        order = np.argsort(key, kind="stable")
        key, vals = key[order], vals[order]
        uniq, start, n = np.unique(key, return_index=True, return_counts=True)
        for u, s0, nn in zip(uniq.tolist(), start.tolist(), n.tolist(), strict=True):
            count[u] = nn
            if nn >= min_count:
                out[:, u] = np.median(vals[s0 : s0 + nn], axis=0)
    grid = out.reshape(4, rows, cols)
    return DisplacementGrid(components_m=grid[:3], magnitude_m=grid[3], count=count.reshape(rows, cols),
                            transform=(cell_m, 0.0, x0_m, 0.0, cell_m if rows_increase_y else -cell_m, y0_m))
