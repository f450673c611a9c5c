"""`slopewatch pipeline coregister` on files: geographic grids, a real DEM pair, bad input refused cleanly."""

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

from server.products.geotiff import read_geotiff, write_geotiff
from shared import cli as shared_cli

DATA = Path(__file__).resolve().parents[1] / "data" / "copernicus-crop"


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    """Run `slopewatch pipeline coregister ARGS` in this process (the console script's own main)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = shared_cli.main(["pipeline", "coregister", *args])
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())


def hills(lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """Terrain in metres over degrees (about 80 m wavelengths at 46 N)."""
    e = (lon - 7.0) * 77_400.0
    n = (lat - 46.0) * 111_150.0
    return np.asarray(60 * np.sin(e / 90.0) + 40 * np.cos(n / 70.0) + 20 * np.sin((e + n) / 45.0))


def centres(tr: Affine, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    return tr.a * (cols + 0.5) + tr.c, tr.e * (rows + 0.5) + tr.f


def test_geographic_degrees_known_shift(tmp_path: Path) -> None:
    res = 0.0001  # degrees: about 7.7 m east, 11.1 m north
    tr = Affine(res, 0.0, 7.0, 0.0, -res, 46.01)
    ref = hills(*centres(tr, (120, 120)))
    x_px, y_px = 0.4, -0.3
    lon, lat = centres(tr, (120, 120))
    dem = hills(lon + x_px * res, lat - y_px * res) + 2.0
    write_geotiff(tmp_path / "r.tif", ref, tr, 4326)
    write_geotiff(tmp_path / "d.tif", dem, tr, 4326)
    proc = run_cli(str(tmp_path / "r.tif"), str(tmp_path / "d.tif"), "--out", str(tmp_path / "a.tif"), "--json")
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(proc.stdout)
    assert rep["shift_px"]["x"] == pytest.approx(x_px, abs=0.02)
    assert rep["shift_px"]["y"] == pytest.approx(y_px, abs=0.02)
    m_lon = 111_412.84 * math.cos(math.radians(45.994))
    assert rep["shift_m"]["x"] == pytest.approx(x_px * res * m_lon, rel=0.05)
    assert rep["shift_m"]["y"] == pytest.approx(-y_px * res * 111_140, rel=0.05)
    assert rep["shift_m"]["z"] == pytest.approx(-2.0, abs=0.05)
    assert rep["grid"]["geographic"] is True
    assert rep["after"]["rms"] < 0.1 * rep["before"]["rms"]


def test_real_copernicus_crop_improves_fit(tmp_path: Path) -> None:
    """Blurred, shifted, resampled Copernicus crop (tests/data/copernicus-crop, SOURCE.txt)."""
    out = tmp_path / "a.tif"
    proc = run_cli(str(DATA / "reference.tif"), str(DATA / "shifted.tif"), "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(proc.stdout)
    assert rep["converged"]
    # the full tiles give (-3.03, -1.78) px (bench/reports/coreg_nuthkaab.md); the crop must agree closely
    assert rep["shift_px"]["x"] == pytest.approx(-3.0, abs=0.3)
    assert rep["shift_px"]["y"] == pytest.approx(-1.8, abs=0.3)
    assert rep["after"]["nmad"] < 0.3 * rep["before"]["nmad"]
    assert abs(rep["after"]["median"]) < 1.0
    assert read_geotiff(out).shape == (80, 80)


def write_pair(tmp_path: Path, dem_crs: int | None = 32632, far: bool = False,
               dem_values: float | None = None) -> tuple[Path, Path]:
    tr = Affine(1.0, 0.0, 500000.0, 0.0, -1.0, 5000000.0)
    rows, cols = np.mgrid[0:60, 0:60].astype(float)
    ref = 10 * np.sin(cols / 7) + 8 * np.cos(rows / 5)
    dem = ref.copy() if dem_values is None else np.full_like(ref, dem_values)
    dtr = Affine(1.0, 0.0, 900000.0 if far else 500000.0, 0.0, -1.0, 5000000.0)
    write_geotiff(tmp_path / "r.tif", ref, tr, 32632)
    write_geotiff(tmp_path / "d.tif", dem, dtr, dem_crs)
    return tmp_path / "r.tif", tmp_path / "d.tif"


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"dem_crs": None}, "CRS"), ({"far": True}, "overlap"), ({"dem_values": np.nan}, "nodata")],
)
def test_bad_input_refused_nothing_written(tmp_path: Path, kwargs: dict[str, object], message: str) -> None:
    ref, dem = write_pair(tmp_path, **kwargs)  # type: ignore[arg-type]
    out = tmp_path / "out" / "a.tif"
    proc = run_cli(str(ref), str(dem), "--out", str(out), "--json")
    assert proc.returncode == 1
    assert message in proc.stderr and proc.stdout == ""
    assert not out.exists() and not (tmp_path / "out").exists()


def test_empty_stable_mask_refused(tmp_path: Path) -> None:
    ref, dem = write_pair(tmp_path)
    write_geotiff(tmp_path / "m.tif", np.zeros((60, 60)), Affine(1.0, 0.0, 500000.0, 0.0, -1.0, 5000000.0), 32632)
    proc = run_cli(str(ref), str(dem), "--out", str(tmp_path / "a.tif"), "--stable", str(tmp_path / "m.tif"))
    assert proc.returncode == 1 and "no stable area" in proc.stderr
    assert not (tmp_path / "a.tif").exists()


def test_missing_file_and_output_over_input(tmp_path: Path) -> None:
    ref, dem = write_pair(tmp_path)
    proc = run_cli(str(ref), str(tmp_path / "nope.tif"), "--out", str(tmp_path / "a.tif"))
    assert proc.returncode == 1 and "nope.tif" in proc.stderr
    proc = run_cli(str(ref), str(dem), "--out", str(dem))
    assert proc.returncode == 1 and "overwrite" in proc.stderr


def test_reference_and_dem_in_different_crs_are_reconciled(tmp_path: Path) -> None:
    """The same real pair with the DEM warped to UTM 31N: the metric shift must not change."""
    from rasterio.crs import CRS
    from rasterio.warp import Resampling, reproject, transform_bounds

    src = read_geotiff(DATA / "shifted.tif")
    h, w = src.shape
    left, top = src.transform.c, src.transform.f
    right, bottom = left + src.transform.a * w, top + src.transform.e * h
    utm = CRS.from_epsg(32631)
    x0, y0, x1, y1 = transform_bounds(src.crs, utm, left, bottom, right, top)
    width, height = math.ceil((x1 - x0) / 240.0), math.ceil((y1 - y0) / 240.0)
    tr = Affine(240.0, 0.0, x0, 0.0, -240.0, y1)
    warped = np.full((height, width), np.nan)
    reproject(src.array, warped, src_transform=src.transform, src_crs=src.crs, src_nodata=np.nan,
              dst_transform=tr, dst_crs=utm, dst_nodata=np.nan, resampling=Resampling.bilinear)
    write_geotiff(tmp_path / "utm.tif", warped, tr, utm)
    geo = json.loads(run_cli(str(DATA / "reference.tif"), str(DATA / "shifted.tif"), "--out",
                             str(tmp_path / "a.tif"), "--json").stdout)
    proc = run_cli(str(DATA / "reference.tif"), str(tmp_path / "utm.tif"), "--out", str(tmp_path / "b.tif"), "--json")
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(proc.stdout)
    assert rep["grid"]["crs"] == "EPSG:32631" and not rep["grid"]["geographic"]
    # UTM grid north is rotated from true north by the meridian convergence (~0.5 deg here): compare lengths
    assert math.hypot(rep["shift_m"]["x"], rep["shift_m"]["y"]) == pytest.approx(
        math.hypot(geo["shift_m"]["x"], geo["shift_m"]["y"]), abs=40.0)  # 40 m = 1/6 of a 240 m pixel
    assert rep["after"]["nmad"] < 0.3 * rep["before"]["nmad"]


def test_unconverged_fit_exits_4_and_writes_nothing(tmp_path: Path) -> None:
    """One iteration cannot reach 1e-6 px on a shifted DEM: exit 4 (not 0), no aligned DEM, the reason said."""
    res = 0.0001
    tr = Affine(res, 0.0, 7.0, 0.0, -res, 46.01)
    lon, lat = centres(tr, (120, 120))
    write_geotiff(tmp_path / "r.tif", hills(lon, lat), tr, 4326)
    write_geotiff(tmp_path / "d.tif", hills(lon + 3.0 * res, lat - 2.0 * res), tr, 4326)
    proc = run_cli(str(tmp_path / "r.tif"), str(tmp_path / "d.tif"), "--out", str(tmp_path / "a.tif"),
                   "--max-iterations", "1", "--tolerance-px", "0.000001", "--json")
    assert proc.returncode == 4, (proc.returncode, proc.stderr)
    assert "not converged after 1 iterations" in proc.stderr and "nothing written" in proc.stderr
    assert proc.stdout == "" and not (tmp_path / "a.tif").exists()
