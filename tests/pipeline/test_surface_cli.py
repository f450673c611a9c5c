"""`slopewatch pipeline surface` and `disparity` as a user runs them: products that open, bad input refused."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import tomli_w

from server.pipeline.pfm import read_pfm
from server.products.geotiff import read_geotiff
from server.products.las import read_las
from server.products.ply import read_ply
from server.products.pointcloud_txt import read_points_txt
from shared.cli import main
from shared.geometry.camera import orientation_from_pose
from shared.geometry.slope_frame import SlopeFrame
from tests.pipeline.rendered_slope import cameras, render, scene

CONES = Path(__file__).parent.parent / "data" / "middlebury-cones-q"


def _site(tmp: Path, crs: int = 2056) -> Path:
    left, right = cameras()
    cams = {}
    for key, cam in (("left", left), ("right", right)):
        m = cam.model
        cams[key] = {"station_id": f"st-{key}", "width_px": m.width_px, "height_px": m.height_px,
                     "fx_px": m.fx_px, "fy_px": m.fy_px, "cx_px": m.cx_px, "cy_px": m.cy_px,
                     "k1": m.k1, "k2": m.k2, "p1": m.p1, "p2": m.p2, "k3": m.k3,
                     "orientation": orientation_from_pose(cam.pose).model_dump()}
    site = {"site_id": "testslope", "crs_epsg": crs, "depth_range_m": [450.0, 700.0], "cameras": cams,
            "areas_of_interest": [{"name": "slope", "camera": "left",
                                   "vertices_px": [[40.0, 30.0], [440.0, 30.0], [440.0, 290.0], [40.0, 290.0]]}]}
    path = tmp / "site.toml"
    path.write_text(tomli_w.dumps(site))
    return path


@pytest.fixture(scope="module")
def epoch(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("epoch")
    frame, tex, cell = scene()
    left, right = cameras()
    for key, cam in (("L", left), ("R", right)):
        cv2.imwrite(str(tmp / f"{key}.jpg"), render(cam, frame, tex, cell), [cv2.IMWRITE_JPEG_QUALITY, 95])
    return tmp, _site(tmp), frame


def test_surface_command_writes_products_that_open(epoch, capsys):
    tmp, site, frame = epoch
    out = tmp / "e000"
    code = main(["pipeline", "surface", "--site", str(site), "--left", str(tmp / "L.jpg"),
                 "--right", str(tmp / "R.jpg"), "--out", str(out), "--grid-step-px", "1", "--json",
                 "--formats", "ply,las,txt"])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report == json.loads((out / "report.json").read_text())
    n = report["points"]
    assert n > 50_000 and report["crs_epsg"] == 2056
    assert {"rectify_s", "match_s", "triangulate_s", "grid_s", "write_s", "total_s"} <= set(report["timings_s"])
    assert report["versions"]["slopewatch"]
    ply = read_ply(out / "cloud.ply")
    assert len(ply.elements["vertex"]) == n
    las, epsg = read_las(out / "cloud.las")
    assert las.header.point_count == n and epsg == 2056
    xyz, _ = read_points_txt(out / "cloud.txt")
    assert len(xyz) == n
    # the cloud lies on the true slope (JPEG and all)
    assert np.median(np.abs(frame.to_slope(xyz)[:, 2])) < 0.15
    dsm = read_geotiff(out / "surface_map.tif", band=None)
    assert dsm.crs is not None and dsm.crs.to_epsg() == 2056
    assert dsm.band_names == ("height_m", "count", "spread_m", "precision_m")
    x0, y0 = dsm.transform @ (0, 0)
    x1, y1 = dsm.transform @ (dsm.shape[1], dsm.shape[0])
    assert x0 <= xyz[:, 0].min() and x1 >= xyz[:, 0].max() and y1 <= xyz[:, 1].min() and y0 >= xyz[:, 1].max()
    assert np.nansum(dsm.array[1]) == n
    mesh = read_ply(out / "mesh.ply")
    assert mesh.faces is not None and len(mesh.faces) > 1000
    assert not any(p.name.startswith(".") for p in tmp.iterdir())

    # the second epoch uses the first as its reference: same grid, band from the reference
    out2 = tmp / "e001"
    assert main(["pipeline", "surface", "--site", str(site), "--left", str(tmp / "L.jpg"),
                 "--right", str(tmp / "R.jpg"), "--reference", str(out), "--out", str(out2)]) == 0
    r2 = json.loads((out2 / "report.json").read_text())
    assert r2["qc"]["band"] == "reference"
    # the text cloud is opt-in (--formats): by default PLY and LAS only, and the report lists what was written
    assert (out2 / "cloud.ply").is_file() and (out2 / "cloud.las").is_file() and not (out2 / "cloud.txt").exists()
    assert "cloud_txt" not in r2["products"] and report["products"]["cloud_txt"] == "cloud.txt"
    s1 = read_geotiff(out / "surface_slope.tif").array
    s2 = read_geotiff(out2 / "surface_slope.tif").array
    assert s1.shape == s2.shape
    # both models lie on the true plane: heights along the fitted Ze against the plane's own height there
    meta = json.loads((out / "surface.json").read_text())
    fitted = SlopeFrame(np.array(meta["slope_frame"]["origin_m"]), np.array(meta["slope_frame"]["axes"]))
    plane_h = float(fitted.to_slope(frame.origin_m)[2])
    for grid in (s1, s2):
        assert np.nanmedian(np.abs(grid - plane_h)) < 0.15
    assert np.nanmedian(np.abs(s1 - s2)) < 0.1
    assert report["qc"]["cell_height"] == "plane"


def test_surface_command_cell_height_median_is_the_median_of_the_cell_points(epoch):
    tmp, site, _ = epoch
    out = tmp / "median"
    assert main(["pipeline", "surface", "--site", str(site), "--left", str(tmp / "L.jpg"), "--right",
                 str(tmp / "R.jpg"), "--out", str(out), "--cell-height", "median"]) == 0
    assert json.loads((out / "report.json").read_text())["qc"]["cell_height"] == "median"
    meta = json.loads((out / "surface.json").read_text())
    fitted = SlopeFrame(np.array(meta["slope_frame"]["origin_m"]), np.array(meta["slope_frame"]["axes"]))
    g = meta["slope_grid"]
    v = read_ply(out / "cloud.ply").elements["vertex"]
    uvh = fitted.to_slope(np.column_stack([v["x"], v["y"], v["z"]]).astype(float))
    col = np.floor((uvh[:, 0] - g["u0_m"]) / g["cell_m"]).astype(int)
    row = np.floor((uvh[:, 1] - g["v0_m"]) / g["cell_m"]).astype(int)
    height = read_geotiff(out / "surface_slope.tif").array
    checked = 0
    for r, c in zip(row[::997], col[::997], strict=True):  # cells picked by a spread of points
        inside = (row == r) & (col == c)
        np.testing.assert_allclose(height[r, c], np.median(uvh[inside, 2]), atol=1e-4)
        checked += 1
    assert checked > 20


def _surface_qc(epoch, option: str, value: float) -> dict:
    """report.json's qc of `pipeline surface` on the test epoch with one option set."""
    tmp, site, _ = epoch
    out = tmp / f"{option.strip('-')}{value}"
    assert main(["pipeline", "surface", "--site", str(site), "--left", str(tmp / "L.jpg"), "--right",
                 str(tmp / "R.jpg"), "--out", str(out), option, str(value)]) == 0
    qc: dict = json.loads((out / "report.json").read_text())["qc"]
    return qc


def test_surface_command_lsm_window_reaches_the_matcher(epoch):
    qc = {window: _surface_qc(epoch, "--lsm-window-px", window) for window in (7, 11)}
    assert [qc[w]["lsm_window_px"] for w in (7, 11)] == [7, 11]
    # 121 pixels per window instead of 49: a smaller matching sigma
    assert qc[11]["median_sigma_px"] < 0.8 * qc[7]["median_sigma_px"]


def test_surface_command_prefilter_reaches_the_matcher(epoch):
    qc = {sigma: _surface_qc(epoch, "--lsm-prefilter-px", sigma) for sigma in (0.0, 0.5)}
    assert [qc[s]["lsm_prefilter_px"] for s in (0.0, 0.5)] == [0.0, 0.5]
    # the same pictures matched through the filter: other refined values, a precision of the same size
    assert qc[0.0]["median_point_precision_m"] != qc[0.5]["median_point_precision_m"]
    assert qc[0.5]["median_sigma_px"] == pytest.approx(qc[0.0]["median_sigma_px"], rel=0.2)


def test_surface_command_island_size_reaches_the_matcher(epoch, capsys):
    qc = {size: _surface_qc(epoch, "--island-min-px", size) for size in (0, 200)}
    assert [qc[s]["island_min_px"] for s in (0, 200)] == [0, 200]
    assert qc[0]["points"] >= qc[200]["points"] > 0
    # the test pair matches as one surface (99.5 %, no islands): at a size above the whole of it every
    # region is an island, and the command says so instead of writing products
    tmp, site, _ = epoch
    out = tmp / "islands-all"
    assert main(["pipeline", "surface", "--site", str(site), "--left", str(tmp / "L.jpg"), "--right",
                 str(tmp / "R.jpg"), "--out", str(out), "--island-min-px", "1000000"]) != 0
    assert "matched" in capsys.readouterr().err
    assert not (out / "report.json").exists()


def test_surface_command_cell_neighbour_weight_reaches_the_grid(epoch):
    qc = {w: _surface_qc(epoch, "--cell-neighbour-weight", w) for w in (0.0, 0.25)}
    assert [qc[w]["cell_neighbour_weight"] for w in (0.0, 0.25)] == [0.0, 0.25]
    # the same points, other cell heights
    tmp = epoch[0]
    heights = [read_geotiff(tmp / f"cell-neighbour-weight{w}" / "surface_slope.tif").array for w in (0.0, 0.25)]
    both = np.isfinite(heights[0]) & np.isfinite(heights[1])
    assert both.mean() > 0.3 and (np.isfinite(heights[0]) == np.isfinite(heights[1])).all()
    assert 0 < float(np.median(np.abs(heights[0] - heights[1])[both])) < 0.1


def test_surface_command_refuses_bad_input_without_products(epoch, capsys, tmp_path):
    tmp, site, _ = epoch
    blank = tmp_path / "blank.jpg"
    cv2.imwrite(str(blank), np.full((320, 480, 3), 128, np.uint8))
    small = tmp_path / "small.jpg"
    cv2.imwrite(str(small), np.zeros((100, 100, 3), np.uint8))
    other = tmp_path / "other"
    other.mkdir()
    (other / "surface.json").write_text(json.dumps({"format": "slopewatch-surface", "format_version": 1,
                                                    "site_id": "elsewhere"}))
    cases = [
        (["--left", str(blank), "--right", str(tmp / "R.jpg")], "texture"),
        (["--left", str(small), "--right", str(tmp / "R.jpg")], "calibration says"),
        (["--left", str(tmp_path / "missing.jpg"), "--right", str(tmp / "R.jpg")], "does not exist"),
        (["--left", str(tmp / "L.jpg"), "--right", str(tmp / "R.jpg"), "--reference", str(other)], "elsewhere"),
        (["--left", str(tmp / "L.jpg"), "--right", str(tmp / "R.jpg"), "--left-camera", "nope"], "nope"),
        (["--left", str(tmp / "L.jpg"), "--right", str(tmp / "R.jpg"), "--lsm-window-px", "8"], "odd number"),
        (["--left", str(tmp / "L.jpg"), "--right", str(tmp / "R.jpg"), "--island-min-px", "-1"], "--island-min-px"),
        (["--left", str(tmp / "L.jpg"), "--right", str(tmp / "R.jpg"), "--lsm-prefilter-px", "-0.5"],
         "--lsm-prefilter-px"),
        (["--left", str(tmp / "L.jpg"), "--right", str(tmp / "R.jpg"), "--cell-neighbour-weight", "1.5"],
         "--cell-neighbour-weight"),
        (["--left", str(tmp / "L.jpg"), "--right", str(tmp / "R.jpg"), "--formats", "ply,xyz"], "--formats ply,xyz"),
    ]
    for extra, message in cases:
        out = tmp_path / "out"
        code = main(["pipeline", "surface", "--site", str(site), *extra, "--out", str(out)])
        err = capsys.readouterr().err
        # the data refusing the pair (no texture, a picture not of the calibrated size) exits 3 as the queue
        # rejects it; bad options and files exit 1
        assert code == (3 if message in {"texture", "calibration says"} else 1) and message in err, (extra, err)
        assert not out.exists()
        assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_surface_refuses_a_non_empty_out_before_computing(epoch, capsys, tmp_path, monkeypatch):
    from server.epoch import surface as service

    tmp, site, _ = epoch
    out = tmp_path / "full"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    monkeypatch.setattr(service, "surface_from_pair", lambda *a, **k: pytest.fail("computed before refusing"))
    code = main(["pipeline", "surface", "--site", str(site), "--left", str(tmp / "L.jpg"), "--right",
                 str(tmp / "R.jpg"), "--out", str(out)])
    assert code == 1 and "exists and is not an empty folder" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


def test_disparity_command_on_cones(tmp_path, capsys):
    out = tmp_path / "d.pfm"
    code = main(["pipeline", "disparity", str(CONES / "left.png"), str(CONES / "right.png"),
                 "--range", "0", "64", "--out", str(out), "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    d = read_pfm(out)
    assert d.shape == (375, 450)
    assert np.isposinf(d).any() and np.isfinite(d).mean() > 0.8
    gt = cv2.imread(str(CONES / "disp_left_x4.png"), cv2.IMREAD_UNCHANGED) / 4.0
    ok = np.isfinite(d) & (gt > 0)
    assert np.median(np.abs(d - gt)[ok]) < 0.3
    assert summary["format_version"] == 1 and json.loads((tmp_path / "d.pfm.json").read_text())["qc"]

    # guided by a prediction (here the first result, +inf holes allowed): a narrow band, the same answer
    guided = tmp_path / "g.pfm"
    assert main(["pipeline", "disparity", str(CONES / "left.png"), str(CONES / "right.png"), "--range", "0", "64",
                 "--predicted", str(out), "--margin", "4", "--out", str(guided),
                 "--sigma-out", str(tmp_path / "s.pfm"), "--confidence-out", str(tmp_path / "c.pfm")]) == 0
    g = read_pfm(guided)
    both = np.isfinite(g) & np.isfinite(d)
    assert both.mean() > 0.75 and np.median(np.abs(g[both] - d[both])) < 0.05
    conf = read_pfm(tmp_path / "c.pfm")
    assert conf.min() >= 0 and conf.max() <= 1 and (conf[~np.isfinite(g)] == 0).all()
    assert np.isfinite(read_pfm(tmp_path / "s.pfm")[np.isfinite(g)]).mean() > 0.9
    capsys.readouterr()

    shutil.copy(CONES / "left.png", tmp_path / "l.png")
    for args, message in [(["--range", "10", "5"], "MIN < MAX"),
                          (["--range", "0", "1e9"], "px wide, at most 4096 px"),
                          (["--range", "-500", "64"], "smaller than the image width (450 px)"),
                          (["--range", "0", "64", "--out", str(tmp_path / "nodir" / "x.pfm")], "does not exist")]:
        full = ["pipeline", "disparity", str(tmp_path / "l.png"), str(CONES / "right.png"), *args]
        if "--out" not in args:
            full += ["--out", str(tmp_path / "bad.pfm")]
        assert main(full) == 1
        assert message in capsys.readouterr().err
    assert not (tmp_path / "bad.pfm").exists()


@pytest.mark.parametrize("failing", ["cloud", "grid"])
def test_surface_failing_beside_the_cloud_writer_leaves_nothing(epoch, tmp_path, monkeypatch, failing):
    """The cloud is written in a thread while the grids are made: a failure of either (a full disk, a bad
    grid) is the stage's error, and neither the output nor its staging folder is left behind."""
    from server.epoch import surface as service
    from server.pipeline import stereo_surface

    tmp, site, _ = epoch
    if failing == "cloud":
        def full_disk(*args, **kwargs):
            raise OSError(28, "No space left on device")
        monkeypatch.setattr(service, "write_cloud", full_disk)
    else:
        def bad_grid(*args, **kwargs):
            raise ValueError("grid of 1 x 1 cells is too large")
        monkeypatch.setattr(stereo_surface, "map_view_surface", bad_grid)
    out = tmp_path / "out"
    try:
        code = main(["pipeline", "surface", "--site", str(site), "--left", str(tmp / "L.jpg"), "--right",
                     str(tmp / "R.jpg"), "--out", str(out)])
    except (OSError, ValueError) as exc:  # the command lets an unexpected error through, with its traceback
        assert ("No space left" if failing == "cloud" else "too large") in str(exc)
    else:
        assert code != 0
    assert list(tmp_path.iterdir()) == []


def test_surface_report_times_the_cloud_written_beside_the_grids(epoch, tmp_path):
    tmp, site, _ = epoch
    out = tmp_path / "out"
    assert main(["pipeline", "surface", "--site", str(site), "--left", str(tmp / "L.jpg"), "--right",
                 str(tmp / "R.jpg"), "--out", str(out)]) == 0
    timings = json.loads((out / "report.json").read_text())["timings_s"]
    assert timings["cloud_write_s"] > 0 and {"grid_s", "write_s", "total_s"} <= set(timings)
    assert (out / "cloud.ply").stat().st_size > 0 and (out / "cloud.las").stat().st_size > 0
