"""Slope-frame grids put into the map view: cells placed by their world position, binned onto a north-up grid.

A slope-frame cell (u, v, height along Ze) has a world position (seed 000 eqs. 1-3 inverted); projected on the
horizontal its footprint shrinks by the cosine of the slope, so a map grid of the same cell size receives at
least one slope cell per map cell where the slope faces the sky, and the mean of those that fall into a map
cell is its value. Faces steeper than the vertical fold over in the map view: there several slope cells share
a map cell and their mean is what the map shows (the slope-frame raster keeps the full detail).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
Transform = tuple[float, float, float, float, float, float]


@dataclass(frozen=True)
class MapGrid:
    """A north-up grid: x = x0 + (col + 0.5) cell, y = y0 - (row + 0.5) cell at cell centres."""

    x0_m: float
    y0_m: float
    cell_m: float
    rows: int
    cols: int

    def transform(self) -> Transform:
        """The GDAL affine transform (a, b, c, d, e, f) of the grid."""
        return (self.cell_m, 0.0, self.x0_m, 0.0, -self.cell_m, self.y0_m)


def cell_centres(transform: Transform, shape: tuple[int, int]) -> tuple[FloatArray, FloatArray]:
    """Grid coordinates (x, y) of every cell centre of a grid with a GDAL affine transform."""
    a, b, c, d, e, f = transform
    rr, cc = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float64)
    return a * (cc + 0.5) + b * (rr + 0.5) + c, d * (cc + 0.5) + e * (rr + 0.5) + f


def world_of_cells(transform: Transform, height_m: FloatArray,
                   to_world: Callable[[FloatArray], FloatArray]) -> FloatArray:
    """World (X, Y, Z) of each cell centre of a slope-frame grid with its height along Ze: (rows*cols, 3), NaN
    where the height is unknown."""
    u, v = cell_centres(transform, height_m.shape[-2:])
    uvh = np.stack([u.ravel(), v.ravel(), np.asarray(height_m, np.float64).ravel()], axis=1)
    out = np.full_like(uvh, np.nan)
    ok = np.isfinite(uvh).all(axis=1)
    if ok.any():
        out[ok] = to_world(uvh[ok])
    return out


def map_grid_for(xy_m: FloatArray, cell_m: float, max_cells: int = 50_000_000) -> MapGrid:
    """The north-up grid of cell_m covering the finite points xy (N, 2), snapped to whole cells."""
    if not cell_m > 0:
        raise ValueError(f"map cell {cell_m} m must be positive")
    ok = np.isfinite(xy_m).all(axis=1)
    if not ok.any():
        raise ValueError("no cell with a world position to place in the map view")
    x0 = float(np.floor(xy_m[ok, 0].min() / cell_m) * cell_m)
    y1 = float(np.ceil(xy_m[ok, 1].max() / cell_m) * cell_m)
    cols = int(np.floor((xy_m[ok, 0].max() - x0) / cell_m)) + 1
    rows = int(np.floor((y1 - xy_m[ok, 1].min()) / cell_m)) + 1
    if rows * cols > max_cells:
        raise ValueError(f"map grid of {rows} x {cols} cells at {cell_m} m is too large")
    return MapGrid(x0, y1, float(cell_m), rows, cols)


def to_map_view(bands: FloatArray, xy_m: FloatArray, grid: MapGrid,
                reduce: Literal["mean", "max"] = "mean") -> FloatArray:
    """Bin per-cell values (B, N) placed at world xy (N, 2) onto grid: (B, rows, cols), NaN where none fell."""
    values = np.atleast_2d(np.asarray(bands, np.float64))
    if values.shape[1] != len(xy_m):
        raise ValueError(f"{values.shape[1]} values per band but {len(xy_m)} positions")
    col = np.floor((xy_m[:, 0] - grid.x0_m) / grid.cell_m)
    row = np.floor((grid.y0_m - xy_m[:, 1]) / grid.cell_m)
    inside = np.isfinite(col) & np.isfinite(row) & (col >= 0) & (col < grid.cols) & (row >= 0) & (row < grid.rows)
    out = np.full((values.shape[0], grid.rows * grid.cols), np.nan)
    for b in range(values.shape[0]):
        keep = inside & np.isfinite(values[b])
        index = (row[keep] * grid.cols + col[keep]).astype(np.int64)
        v = values[b, keep]
        if reduce == "mean":
            total = np.bincount(index, weights=v, minlength=out.shape[1])
            count = np.bincount(index, minlength=out.shape[1])
            filled = count > 0
            out[b, filled] = total[filled] / count[filled]
        else:
            top = np.full(out.shape[1], -np.inf)
            np.maximum.at(top, index, v)
            filled = np.isfinite(top)
            out[b, filled] = top[filled]
    return out.reshape(values.shape[0], grid.rows, grid.cols)
