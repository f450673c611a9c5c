"""Bring one raster onto another's grid (CRS, transform, shape) with rasterio's warper, in memory."""

from __future__ import annotations

from typing import Any

import numpy as np
from rasterio.crs import CRS
from rasterio.errors import CRSError
from rasterio.transform import Affine
from rasterio.warp import Resampling, reproject

from server.pipeline.grid import FloatArray, GridGeometry, sample_bilinear


class GridMismatchError(ValueError):
    """Two rasters cannot be brought onto one grid (missing or incompatible CRS)."""


def geometry_of(transform: Affine, shape: tuple[int, int], crs: CRS | None) -> GridGeometry:
    """GridGeometry of a raster (units from its CRS)."""
    geographic = bool(crs is not None and crs.is_geographic)
    unit = 1.0
    if crs is not None and not geographic:
        factor: Any = crs.linear_units_factor[1] if crs.is_projected else 1.0
        unit = float(factor)
    return GridGeometry(transform=(transform.a, transform.b, transform.c, transform.d, transform.e, transform.f),
                        shape=shape, geographic=geographic, linear_unit_m=unit)


def resample_onto(
    array: FloatArray,
    transform: Affine,
    crs: CRS | None,
    target_transform: Affine,
    target_shape: tuple[int, int],
    target_crs: CRS | None,
    method: str = "bilinear",
) -> FloatArray:
    """Resample array (NaN = nodata) onto the target grid; refuses when CRSs are missing or irreconcilable."""
    if (crs is None) != (target_crs is None):
        raise GridMismatchError("one raster has a CRS and the other has none; cannot relate their grids")
    if crs is not None and target_crs is not None and crs != target_crs:
        epsg, target_epsg = crs.to_epsg(), target_crs.to_epsg()
        if epsg is not None and epsg == target_epsg:
            crs = target_crs
    if crs == target_crs and transform == target_transform and array.shape == target_shape:
        return np.array(array, dtype=np.float64)  # same grid: nothing to warp
    if crs == target_crs and method == "bilinear" and _same_pixels(transform, target_transform):
        return _offset_bilinear(array, transform, target_transform, target_shape)
    src_crs = crs if crs is not None else CRS.from_epsg(3857)  # both missing: treat as one local metric plane
    dst_crs = target_crs if target_crs is not None else src_crs
    out = np.full(target_shape, np.nan, dtype=np.float64)
    try:
        reproject(source=np.ascontiguousarray(array, dtype=np.float64), destination=out,
                  src_transform=transform, src_crs=src_crs, src_nodata=np.nan,
                  dst_transform=target_transform, dst_crs=dst_crs, dst_nodata=np.nan,
                  resampling=Resampling[method])
    except (CRSError, ValueError, RuntimeError) as exc:
        raise GridMismatchError(f"cannot transform between {crs} and {target_crs}: {exc}") from exc
    return out


def _same_pixels(a: Affine, b: Affine) -> bool:
    """Same pixel size and orientation (grids differ by a translation only)."""
    return all(abs(x - y) <= 1e-9 * max(abs(x), abs(y), 1e-12) for x, y in
               ((a.a, b.a), (a.b, b.b), (a.d, b.d), (a.e, b.e)))


def _offset_bilinear(array: FloatArray, transform: Affine, target_transform: Affine,
                     target_shape: tuple[int, int]) -> FloatArray:
    """Bilinear resampling between grids that differ by a translation (what GDAL's bilinear gives there)."""
    inv = ~transform
    col0, row0 = inv @ (target_transform.c, target_transform.f)  # target corner in source pixel coordinates
    rows, cols = target_shape
    src = np.asarray(array, dtype=np.float64)
    # the centre of target column j sits at source pixel coordinate col0 + j + 0.5, i.e. sample index col0 + j
    c = np.arange(cols, dtype=np.float64) + col0
    r = np.arange(rows, dtype=np.float64) + row0
    cc, rr = np.meshgrid(c, r)
    return sample_bilinear(src, cc, rr)
