"""`slopewatch pipeline change` end to end on surface folders built from the digital twin's exact truth."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.pipeline.grid import sample_bilinear
from server.products.geotiff import read_geotiff, write_geotiff
from server.products.vectors import read_vectors_csv
from shared import cli as shared_cli
from shared.config import load_config
from shared.config.site import SiteConfig
from shared.geometry.slope_frame import SlopeFrame

ROOT = Path(__file__).resolve().parents[2]


def _generator() -> Any:
    spec = importlib.util.spec_from_file_location("change_twin_surfaces", ROOT / "bench" / "change_twin_surfaces.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def twin(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    gen = _generator()
    root = tmp_path_factory.mktemp("twin")
    window = gen.Window(u0_m=44.0, v0_m=-5.0, width_m=46.0, height_m=30.0, cell_m=0.25)
    # three epochs of the accelerating saxe lobe: epoch 1 moves 0.1-0.35 m inside this window
    info: dict[str, Any] = gen.make_twin_surfaces(root, epochs=3, window=window,
                                                   offsets_m={1: (0.06, -0.04, 0.03)})
    return info


def slopewatch(*args: str) -> subprocess.CompletedProcess[str]:
    """Run the slopewatch console script's main in this process, capturing its output."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = shared_cli.main(list(args))
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())


def run_change(twin: dict[str, Any], out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return slopewatch("pipeline", "change", "--site", twin["site"], "--reference", twin["epochs"][0],
                      "--epoch", twin["epochs"][1], "--out", str(out), "--json", *extra)


def test_change_end_to_end_against_twin_truth(twin: dict[str, Any], tmp_path: Path) -> None:
    out = tmp_path / "change"
    proc = run_change(twin, out)
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(proc.stdout)
    assert rep == json.loads((out / "report.json").read_text())
    # co-registration on stable ground removes the planted misalignment (what to add: the opposite)
    shift = rep["coregistration"]["shift_m"]
    assert shift["z"] == pytest.approx(-0.03, abs=0.005)
    assert np.hypot(shift["x"] * 4 - 0.06 * 4, shift["y"] * 4 + 0.04 * 4) < 0.1  # within 2.5 cm
    assert rep["stable_after"]["nmad"] < 0.015 and abs(rep["stable_after"]["mean"]) < 0.005
    assert rep["stable_before"]["rms"] > rep["stable_after"]["rms"]
    assert rep["change_mask"]["changed_area_m2"] > 20
    cell = rep["grid"]["cell_m"][0]
    width = 2 * round((2.0 / cell - 1) / 2) + 1  # the quarter test's window: about 2 m, at least 5 cells
    assert rep["change_mask"]["quarter_test_window_cells"] == (width if width >= 5 else 0)
    # vectors against the truth displacement (slope frame)
    truth = np.load(twin["truth"][1])
    d, u, v = truth["displacement_slope_m"], truth["u_m"][0], truth["v_m"][:, 0]
    frame = SlopeFrame(np.array(twin["frame"]["origin_m"]), np.array(twin["frame"]["axes"]))
    for name in ("relaxation", "area"):
        c = read_vectors_csv(out / f"vectors_{name}.csv")
        s = frame.to_slope(np.column_stack([c["x1_m"], c["y1_m"], c["z1_m"]]))
        e = frame.to_slope(np.column_stack([c["x2_m"], c["y2_m"], c["z2_m"]]))
        cols, rows = (s[:, 0] - u[0]) / 0.25, (s[:, 1] - v[0]) / 0.25
        tr = np.stack([sample_bilinear(d[..., k].astype(float), cols, rows) for k in range(3)], axis=1)
        err = np.linalg.norm((e - s) - tr, axis=1)
        assert len(err) >= 15, name
        assert float(np.sqrt(np.mean(err**2))) < 0.02, name
        assert float(np.max(err)) < 0.06, name
    diff = read_geotiff(out / "difference.tif")
    assert diff.shape == (120, 184) and diff.crs is None
    disp = read_geotiff(out / "displacement.tif", band=None)
    assert disp.band_names == ("d1_m", "d2_m", "d3_m", "magnitude_m") and np.isfinite(disp.array[3]).any()
    assert read_geotiff(out / "change_mask.tif").array.max() == 1
    gj = json.loads((out / "vectors_relaxation.geojson").read_text())
    site = load_config(twin["site"], SiteConfig)
    assert gj["format_version"] == 1 and gj["crs"]["properties"]["name"] == f"urn:ogc:def:crs:EPSG::{site.crs_epsg}"
    assert len(gj["features"]) == rep["matchers"]["relaxation"]["vectors"]
    for png in ("difference.png", "displacement.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "virtual_points.csv").read_text().startswith("# slopewatch-series 1")
    assert not list(tmp_path.glob(".change.partial-*"))


def test_refuses_nonempty_out_wrong_site_and_no_stable(twin: dict[str, Any], tmp_path: Path) -> None:
    out = tmp_path / "busy"
    out.mkdir()
    (out / "x").write_text("keep")
    proc = run_change(twin, out)
    assert proc.returncode == 1 and "not an empty folder" in proc.stderr
    assert (out / "x").read_text() == "keep"

    ref = Path(twin["epochs"][0])
    mask = tmp_path / "none.tif"
    sr = read_geotiff(ref / "surface_slope.tif")
    write_geotiff(mask, np.zeros(sr.shape), sr.transform, None)
    proc = run_change(twin, tmp_path / "o2", "--stable", str(mask))
    assert proc.returncode == 3 and "no stable area" in proc.stderr  # refused by the data, as the queue does
    assert not (tmp_path / "o2").exists() and not list(tmp_path.glob(".o2.partial-*"))

    bad = tmp_path / "badref"
    bad.mkdir()
    for f in ref.iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
    meta = json.loads((bad / "surface.json").read_text())
    (bad / "surface.json").write_text(json.dumps({**meta, "format_version": 7}))
    cmd = ["pipeline", "change", "--site", twin["site"], "--reference", str(bad), "--epoch", twin["epochs"][1],
           "--out", str(tmp_path / "o3")]
    proc = slopewatch(*cmd)
    assert proc.returncode == 1 and "newer" in proc.stderr and not (tmp_path / "o3").exists()
    (bad / "surface.json").write_text(json.dumps({**meta, "site_id": "elsewhere"}))
    proc = slopewatch(*cmd)
    assert proc.returncode == 1 and "elsewhere" in proc.stderr


def test_previous_change_folders_extend_the_series(twin: dict[str, Any], tmp_path: Path) -> None:
    first = tmp_path / "c1"
    assert run_change(twin, first).returncode == 0
    proc = slopewatch("pipeline", "change", "--site", twin["site"], "--reference", twin["epochs"][0],
                      "--epoch", twin["epochs"][2], "--out", str(tmp_path / "c2"), "--previous", str(first), "--json")
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(proc.stdout)
    n_points = len(rep["virtual_points"])
    assert rep["series"]["points"] == n_points > 0
    doc = json.loads((tmp_path / "c2" / "virtual_points_series.json").read_text())
    assert len(doc["rows"]) == 2 * n_points
    times = [r["time_utc"] for r in doc["rows"] if r["point"] == doc["rows"][0]["point"]]
    assert times == sorted(times) and len(set(times)) == 2
    assert (tmp_path / "c2" / "virtual_points_series.png").read_bytes()[:4] == b"\x89PNG"
    proc = slopewatch("pipeline", "change", "--site", twin["site"], "--reference", twin["epochs"][0],
                      "--epoch", twin["epochs"][2], "--out", str(tmp_path / "c3"), "--previous", str(tmp_path))
    assert proc.returncode == 1 and "not a change folder" in proc.stderr


def test_series_of_rows_drops_a_40cm_gross_error(tmp_path: Path) -> None:
    from server.commands.pipeline.change import _write_series

    rng = np.random.default_rng(4)
    rows = []
    for day in range(30):
        mag = 0.01 * day + rng.normal(0, 0.02)
        if day == 15:
            mag -= 0.40
        rows.append({"time_utc": f"2026-06-{day + 1:02d}T10:00:00Z", "point": "p1", "magnitude_m": mag})
    summary = _write_series(tmp_path, rows, "twin")
    assert summary["per_point"]["p1"]["gross_errors"] == 1
    doc = json.loads((tmp_path / "virtual_points_series.json").read_text())
    r15 = doc["rows"][15]
    assert r15["gross_error"] is True and abs(r15["smoothed_m"] - 0.15) < 0.03
    assert abs(doc["rows"][15]["velocity_m_per_day"] - 0.01) < 0.004


def test_picture_options_refuse_missing_or_wrong_size_pictures(twin: dict[str, Any], tmp_path: Path) -> None:
    import cv2

    proc = run_change(twin, tmp_path / "grid")
    assert proc.returncode == 0, proc.stderr
    src = json.loads(proc.stdout)["virtual_points_source"]
    assert src["method"] == "grid_area_ncc" and "not found" in src["note"]  # generated surfaces: no pictures
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((20, 30), np.uint8))
    proc = run_change(twin, tmp_path / "o1", "--reference-pictures", str(tmp_path / "nope.png"), str(small),
                      "--epoch-pictures", str(small), str(small))
    assert proc.returncode == 1 and "nope.png: no such picture" in proc.stderr
    proc = run_change(twin, tmp_path / "o2", "--reference-pictures", str(small), str(small),
                      "--epoch-pictures", str(small), str(small))
    assert proc.returncode == 3 and "30 x 20 px, but camera" in proc.stderr  # the data refuses: exit 3
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()


def test_change_products_open_georeferenced(twin: dict[str, Any], tmp_path: Path) -> None:
    """difference/change_mask/displacement_map.tif are in the site's EPSG and put each value where the
    slope-frame cell lies on the ground; the slope-frame rasters carry the frame's definition."""
    import rasterio

    out = tmp_path / "geo"
    assert run_change(twin, out).returncode == 0
    site = load_config(twin["site"], SiteConfig)
    frame = SlopeFrame(np.array(twin["frame"]["origin_m"]), np.array(twin["frame"]["axes"]))
    with rasterio.open(out / "difference.tif") as ds:
        tags = ds.tags()
        slope_diff, slope_tr = ds.read(1), ds.transform
    assert json.loads(tags["origin_m"]) == pytest.approx(list(frame.origin_m))
    assert np.array(json.loads(tags["axes_rows_xe_ye_ze"])) == pytest.approx(frame.axes)
    assert tags["world_crs_epsg"] == str(site.crs_epsg)
    heights = read_geotiff(Path(twin["epochs"][0]) / "surface_slope.tif", band=None).array[0]
    rows, cols = np.nonzero(np.isfinite(slope_diff) & np.isfinite(heights))
    pick = np.random.default_rng(0).choice(len(rows), 400, replace=False)
    r, c = rows[pick], cols[pick]
    u = slope_tr.a * (c + 0.5) + slope_tr.c
    v = slope_tr.e * (r + 0.5) + slope_tr.f
    world = frame.to_world(np.column_stack([u, v, heights[r, c]]))
    for name in ("difference_map.tif", "change_mask_map.tif", "displacement_map.tif"):
        with rasterio.open(out / name) as ds:
            assert ds.crs is not None and ds.crs.to_epsg() == site.crs_epsg, name
            left, bottom, right, top = ds.bounds
            # on the ground: every slope cell's world position falls inside the map raster
            assert (world[:, 0] > left).all() and (world[:, 0] < right).all(), name
            assert (world[:, 1] > bottom).all() and (world[:, 1] < top).all(), name
            assert ds.transform.e < 0 and abs(ds.transform.b) == 0.0, name  # north up
            if name == "difference_map.tif":
                values = np.array([v[0] for v in ds.sample(world[:, :2])])
    # the map cell at a slope cell's ground position holds about that cell's difference (the difference
    # varies over metres, a map cell is 0.25 m)
    ok = np.isfinite(values)
    assert ok.mean() > 0.9
    assert float(np.median(np.abs(values[ok] - slope_diff[r, c][ok]))) < 0.01
    gj = json.loads((out / "vectors_relaxation.geojson").read_text())
    assert gj["crs"]["properties"]["name"] == f"urn:ogc:def:crs:EPSG::{site.crs_epsg}"
