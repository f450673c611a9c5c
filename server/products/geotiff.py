"""GeoTIFF read/write for surface models, differences and displacement grids (rasterio).

Writes are atomic (temp file in the same folder, fsync, rename, fsync folder) and carry a format
tag ``SLOPEWATCH_FORMAT_VERSION``; a file tagged with a newer version than this reader is refused.
Files without the tag (a user's own DEM) are read as foreign GeoTIFFs.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rasterio
from rasterio.crs import CRS
from rasterio.errors import RasterioIOError
from rasterio.transform import Affine

from shared.errors import FormatError, SlopewatchError
from shared.fsutil import fsync_dir
from shared.versions import check_version

FORMAT_NAME = "slopewatch-raster"
FORMAT_VERSION = 1
TAG_FORMAT = "SLOPEWATCH_FORMAT"
TAG_VERSION = "SLOPEWATCH_FORMAT_VERSION"
DEFAULT_NODATA = -9999.0


@dataclass(frozen=True)
class Raster:
    """A georeferenced grid: array (rows, cols) or (bands, rows, cols), NaN where nodata."""

    array: np.ndarray
    transform: Affine
    crs: CRS | None
    nodata: float | None = None
    tags: Mapping[str, str] = field(default_factory=dict)
    band_names: tuple[str, ...] = ()

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the grid."""
        return (int(self.array.shape[-2]), int(self.array.shape[-1]))

    @property
    def is_geographic(self) -> bool:
        """True when horizontal units are degrees."""
        return bool(self.crs is not None and self.crs.is_geographic)


def _as_crs(crs: CRS | str | int | None) -> CRS | None:
    if crs is None or isinstance(crs, CRS):
        return crs
    if isinstance(crs, int):
        return CRS.from_epsg(crs)
    return CRS.from_user_input(crs)


def _as_transform(transform: Affine | Sequence[float]) -> Affine:
    if isinstance(transform, Affine):
        return transform
    values = [float(v) for v in transform]
    if len(values) not in (6, 9):
        raise ValueError("transform needs 6 coefficients (a, b, c, d, e, f)")
    return Affine(*values[:6])


def write_geotiff(
    path: str | Path,
    array: np.ndarray,
    transform: Affine | Sequence[float],
    crs: CRS | str | int | None,
    nodata: float | None = DEFAULT_NODATA,
    tags: Mapping[str, Any] | None = None,
    band_names: Sequence[str] = (),
) -> Path:
    """Write a 2D (rows, cols) or 3D (bands, rows, cols) float grid atomically; NaN is stored as nodata."""
    final = Path(path)
    data = np.asarray(array)
    if data.ndim == 2:
        data = data[np.newaxis]
    if data.ndim != 3 or data.shape[1] == 0 or data.shape[2] == 0:
        raise ValueError(f"array must be (rows, cols) or (bands, rows, cols), got shape {np.shape(array)}")
    if band_names and len(band_names) != data.shape[0]:
        raise ValueError("band_names must name every band")
    floating = np.issubdtype(data.dtype, np.floating)
    dtype = np.float32 if floating and data.dtype.itemsize <= 4 else data.dtype
    if floating and nodata is not None:
        data = np.where(np.isfinite(data), data, nodata).astype(dtype)
    all_tags = {str(k): str(v) for k, v in (tags or {}).items()}
    all_tags[TAG_FORMAT] = FORMAT_NAME
    all_tags[TAG_VERSION] = str(FORMAT_VERSION)
    profile: dict[str, Any] = {
        "driver": "GTiff", "width": data.shape[2], "height": data.shape[1], "count": data.shape[0],
        "dtype": np.dtype(dtype).name, "crs": _as_crs(crs), "transform": _as_transform(transform),
        "nodata": nodata, "compress": "deflate", "num_threads": "ALL_CPUS",  # GDAL compresses blocks in parallel
    }
    if floating:
        profile["predictor"] = 3
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    try:
        with rasterio.open(tmp, "w", **profile) as dst:
            dst.write(data)
            dst.update_tags(**all_tags)
            for i, name in enumerate(band_names, start=1):
                dst.set_band_description(i, name)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, final)
        fsync_dir(final.parent)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    return final


def read_geotiff(path: str | Path, band: int | None = 1) -> Raster:
    """Read one band (or all with band=None) as float64 with NaN for nodata; refuse newer format versions."""
    source = str(path)
    try:
        with rasterio.open(source) as src:
            tags = dict(src.tags())
            version = tags.get(TAG_VERSION)
            if version is not None:
                try:
                    number = int(version)
                except ValueError as exc:
                    raise FormatError(source, TAG_VERSION, f"not an integer: {version!r}") from exc
                check_version(number, source, FORMAT_VERSION, field=TAG_VERSION)
            if band is not None and not 1 <= band <= src.count:
                raise SlopewatchError(f"{source}: has {src.count} band(s), band {band} requested")
            raw = src.read(band if band is not None else None, masked=True)
            data = np.ma.filled(raw.astype(np.float64), np.nan)
            if np.issubdtype(raw.dtype, np.floating):
                data[~np.isfinite(data)] = np.nan
            names = tuple(d or "" for d in src.descriptions)
            return Raster(array=data, transform=src.transform, crs=src.crs, nodata=src.nodata,
                          tags=tags, band_names=names if band is None else (names[band - 1],))
    except RasterioIOError as exc:
        raise SlopewatchError(f"{source}: cannot be read as a GeoTIFF ({exc})") from exc
