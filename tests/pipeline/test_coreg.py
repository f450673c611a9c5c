"""Nuth & Kääb co-registration: known sub-pixel shifts on synthetic terrain, grids, units, bad input."""

from __future__ import annotations

import contextlib
import io
import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest
from rasterio.transform import Affine

from server.pipeline.coregister import CoregistrationError, coregister_dem
from server.pipeline.grid import GridGeometry, sample_bilinear, shift_bilinear
from server.pipeline.nuth_kaab import fit_nuth_kaab
from server.products.geotiff import read_geotiff, write_geotiff
from shared import cli as shared_cli


def terrain(e: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Smooth hilly terrain in metres from metric coordinates (slopes in every direction)."""
    return np.asarray(40 * np.sin(e / 37.0) + 25 * np.cos(n / 23.0) + 15 * np.sin((e + 2 * n) / 19.0)
            + 0.05 * e + 5 * np.cos((e - n) / 11.0), dtype=float)


def grid_xy(tr: Affine, shape: tuple[int, int], dcol: float = 0.0, drow: float = 0.0) -> tuple[np.ndarray, ...]:
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    c, r = cols + 0.5 + dcol, rows + 0.5 + drow
    return (tr.a * c + tr.b * r + tr.c, tr.d * c + tr.e * r + tr.f)


@pytest.mark.parametrize(("x", "y", "z"), [(0.37, -0.81, 0.25), (2.6, 1.3, -1.5), (-4.2, 0.05, 0.0)])
def test_known_subpixel_shift_same_grid(x: float, y: float, z: float) -> None:
    tr = Affine(2.0, 0.0, 1000.0, 0.0, -2.0, 5000.0)
    shape = (160, 180)
    ref = terrain(*grid_xy(tr, shape))
    dem = terrain(*grid_xy(tr, shape, x, y)) - z  # DEM(c, r) shows REF(c + x, r + y), z too low
    fit = fit_nuth_kaab(ref, dem)
    assert fit.converged
    assert abs(fit.x_px - x) < 0.01 and abs(fit.y_px - y) < 0.01
    assert abs(fit.z_m - z) < 0.02


def test_noise_nodata_and_result_statistics() -> None:
    rng = np.random.default_rng(7)
    tr = Affine(1.0, 0.0, 0.0, 0.0, -1.0, 0.0)
    shape = (150, 150)
    ref = terrain(*grid_xy(tr, shape)) + rng.normal(0, 0.05, shape)
    dem = terrain(*grid_xy(tr, shape, 1.4, -0.7)) + 0.3 + rng.normal(0, 0.05, shape)
    dem[20:40, 30:60] = np.nan
    ref[100:110, :] = np.nan
    res = coregister_dem(ref, dem, GridGeometry(transform=(1, 0, 0, 0, -1, 0), shape=shape))
    assert abs(res.fit.x_px - 1.4) < 0.03 and abs(res.fit.y_px + 0.7) < 0.03
    assert res.shift_m[0] == pytest.approx(res.fit.x_px) and res.shift_m[1] == pytest.approx(-res.fit.y_px)
    assert res.shift_m[2] == pytest.approx(-0.3, abs=0.02)
    assert res.after.nmad < 0.1 < res.before.nmad
    assert abs(res.after.median) < 0.01
    assert np.isnan(res.aligned[25, 40])


def test_stable_mask_ignores_moving_ground() -> None:
    tr = Affine(1.0, 0.0, 0.0, 0.0, -1.0, 0.0)
    shape = (160, 160)
    ref = terrain(*grid_xy(tr, shape))
    dem = terrain(*grid_xy(tr, shape, 0.6, 0.4))
    dem[:, 80:] += 3.0  # a landslide lowered ... raised half the scene
    stable = np.zeros(shape, dtype=bool)
    stable[:, :75] = True
    res = coregister_dem(ref, dem, GridGeometry(transform=(1, 0, 0, 0, -1, 0), shape=shape), stable)
    assert abs(res.fit.x_px - 0.6) < 0.02 and abs(res.fit.y_px - 0.4) < 0.02
    assert abs(res.shift_m[2]) < 0.02
    assert res.after_stable is not None and res.after_stable.rms < 0.05


def test_bilinear_shift_matches_reference_sampler() -> None:
    a = np.random.default_rng(3).normal(size=(9, 11))
    a[4, 5] = np.nan
    rows, cols = np.mgrid[0:9, 0:11].astype(float)
    for dc, dr in [(0.3, 0.0), (-1.25, 2.5), (1.0, -1.0), (0.0, 0.0)]:
        fast = shift_bilinear(a, dc, dr)
        slow = sample_bilinear(a, cols - dc, rows - dr)
        np.testing.assert_array_equal(np.isnan(fast), np.isnan(slow))
        np.testing.assert_allclose(fast[np.isfinite(fast)], slow[np.isfinite(slow)], atol=1e-12)


def test_geographic_pixel_to_metres() -> None:
    g = GridGeometry(transform=(0.001, 0.0, 5.0, 0.0, -0.001, 46.0), shape=(100, 100), geographic=True)
    east, north = g.pixel_offset_to_metres(1.0, 1.0)
    assert east == pytest.approx(0.001 * 111320 * math.cos(math.radians(45.95)), rel=3e-3)
    assert north == pytest.approx(-0.001 * 111140, rel=3e-3)
    back = g.metres_to_pixel_offset(east, north)
    assert back == pytest.approx((1.0, 1.0))


def test_refuses_all_nodata_and_no_stable() -> None:
    g = GridGeometry(transform=(1, 0, 0, 0, -1, 0), shape=(50, 50))
    ref = terrain(*grid_xy(Affine(1, 0, 0, 0, -1, 0), (50, 50)))
    with pytest.raises(CoregistrationError, match="all nodata"):
        coregister_dem(ref, np.full((50, 50), np.nan), g)
    with pytest.raises(CoregistrationError, match="no stable"):
        coregister_dem(ref, ref + 1, g, np.zeros((50, 50), dtype=bool))
    flat = np.zeros((50, 50))
    with pytest.raises(CoregistrationError, match="usable pixels"):
        coregister_dem(flat, flat + 1, g)


# --- command end to end --------------------------------------------------------------------------------


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    """Run `slopewatch pipeline coregister ARGS` in this process (the console script's own main)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = shared_cli.main(["pipeline", "coregister", *args])
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())


def test_cli_different_grids_projected(tmp_path: Path) -> None:
    """Reference at 1 m, DEM at 1.5 m on another origin; known metric shift recovered."""
    ref_tr = Affine(1.0, 0.0, 600000.0, 0.0, -1.0, 5100000.0)
    dem_tr = Affine(1.5, 0.0, 600020.3, 0.0, -1.5, 5099980.7)
    ref = terrain(*(v - w for v, w in zip(grid_xy(ref_tr, (260, 260)), (600000.0, 5100000.0), strict=True)))
    east_true, north_true, z_true = 1.2, -0.75, 0.4  # what to add to the DEM to align it
    e, n = grid_xy(dem_tr, (140, 140))
    # the DEM shows at p the terrain that belongs at p + (east, north), and is z too low
    dem = terrain(e + east_true - 600000.0, n + north_true - 5100000.0) - z_true
    write_geotiff(tmp_path / "ref.tif", ref, ref_tr, 32632)
    write_geotiff(tmp_path / "dem.tif", dem, dem_tr, 32632)
    out = tmp_path / "aligned.tif"
    proc = run_cli(str(tmp_path / "ref.tif"), str(tmp_path / "dem.tif"), "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(proc.stdout)
    assert rep["shift_px"]["x"] == pytest.approx(east_true / 1.5, abs=0.02)
    assert rep["shift_px"]["y"] == pytest.approx(-north_true / 1.5, abs=0.02)
    assert rep["shift_m"]["x"] == pytest.approx(east_true, abs=0.03)
    assert rep["shift_m"]["y"] == pytest.approx(north_true, abs=0.03)
    assert rep["shift_m"]["z"] == pytest.approx(z_true, abs=0.03)
    assert rep["after"]["nmad"] < rep["before"]["nmad"]
    aligned = read_geotiff(out)
    assert aligned.shape == (140, 140) and aligned.crs is not None and aligned.crs.to_epsg() == 32632


def test_offset_grid_fast_path_matches_gdal_bilinear() -> None:
    from rasterio.crs import CRS
    from rasterio.warp import Resampling, reproject

    from server.pipeline.resample import resample_onto

    rng = np.random.default_rng(0)
    a = np.cumsum(np.cumsum(rng.normal(size=(60, 70)), 0), 1)
    a[10, 10] = np.nan
    t1 = Affine(1.0, 0, 600000.0, 0, -1.0, 5100000.0)
    t2 = Affine(1.0, 0, 600003.3, 0, -1.0, 5099998.6)
    crs = CRS.from_epsg(32632)
    fast = resample_onto(a, t1, crs, t2, (50, 55), crs)
    gdal = np.full((50, 55), np.nan)
    reproject(a, gdal, src_transform=t1, src_crs=crs, src_nodata=np.nan, dst_transform=t2, dst_crs=crs,
              dst_nodata=np.nan, resampling=Resampling.bilinear)
    both = np.isfinite(fast) & np.isfinite(gdal)
    assert both.sum() > 2500
    np.testing.assert_allclose(fast[both], gdal[both], atol=1e-9)
