"""GeoTIFF product writer/reader: round trip, nodata, format version, atomic write."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rasterio
from rasterio.transform import Affine

from server.products.geotiff import TAG_VERSION, read_geotiff, write_geotiff
from shared.errors import FormatError, SlopewatchError


def test_round_trip_keeps_values_nan_crs_transform(tmp_path: Path) -> None:
    arr = np.arange(12, dtype=np.float64).reshape(3, 4) / 7.0
    arr[1, 2] = np.nan
    tr = Affine(0.5, 0.0, 600000.0, 0.0, -0.5, 5100000.0)
    out = write_geotiff(tmp_path / "d.tif", arr, tr, 2056, tags={"epoch": "2026-01-01"})
    r = read_geotiff(out)
    assert r.crs is not None and r.crs.to_epsg() == 2056
    assert r.transform == tr
    assert np.isnan(r.array[1, 2])
    np.testing.assert_allclose(np.nan_to_num(r.array), np.nan_to_num(arr), atol=1e-6)
    assert r.tags["epoch"] == "2026-01-01"
    assert not r.is_geographic


def test_multiband_with_names(tmp_path: Path) -> None:
    arr = np.random.default_rng(0).normal(size=(3, 5, 6))
    write_geotiff(tmp_path / "v.tif", arr, (2, 0, 0, 0, -2, 10), "EPSG:4326", band_names=("dx", "dy", "dz"))
    r = read_geotiff(tmp_path / "v.tif", band=None)
    assert r.array.shape == (3, 5, 6) and r.band_names == ("dx", "dy", "dz") and r.is_geographic
    with pytest.raises(SlopewatchError, match="band 4"):
        read_geotiff(tmp_path / "v.tif", band=4)


def test_newer_version_refused(tmp_path: Path) -> None:
    p = write_geotiff(tmp_path / "n.tif", np.ones((2, 2)), (2, 0, 0, 0, -2, 0), 2056)
    with rasterio.open(p, "r+") as dst:
        dst.update_tags(**{TAG_VERSION: "99"})
    with pytest.raises(FormatError, match="newer"):
        read_geotiff(p)


def test_failed_write_leaves_nothing(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        write_geotiff(tmp_path / "bad.tif", np.ones((2, 2, 2, 2)), (2, 0, 0, 0, -2, 0), 2056)
    with pytest.raises(Exception):  # noqa: B017 - rasterio raises its own CRS error type
        write_geotiff(tmp_path / "bad.tif", np.ones((2, 2)), (2, 0, 0, 0, -2, 0), "EPSG:not-a-crs")
    assert list(tmp_path.iterdir()) == []


def test_unreadable_file_has_clear_message(tmp_path: Path) -> None:
    p = tmp_path / "x.tif"
    p.write_bytes(b"not a tiff")
    with pytest.raises(SlopewatchError, match="cannot be read"):
        read_geotiff(p)
