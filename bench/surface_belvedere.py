"""Benchmark: a surface model of the Belvedere Glacier terminus from one epoch of the real fixed stereo pair.

Data: ../shared/data/icepy4d-belvedere (see its SOURCE.txt), used in place, nothing downloaded or copied.
  - images 1200 x 800 px, downscaled by 5.01 from 6012 x 4008; calibrations assets/calib/camN.txt (OpenCV
    model, full resolution) and target image coordinates assets/targets/IMG_xxxx.csv (full resolution) are
    scaled here with pixel centres preserved: u' = (u + 0.5) / 5.01 - 0.5 (CameraModel.scaled does the same
    to cx, cy). `pipeline resect --scale` multiplies only (u * s), which would shift every target by -0.4 px
    against the principal point, so the bench writes pre-scaled CSVs and resects with --scale 1.
  - cam1 sees F11 only at epoch 0 (3 targets at epochs 1-3 < the 4 that resection needs): epoch 0 is used.
  - the data/calib/*.xml files are in Metashape form (cx, cy as offsets from the centre) and differ slightly
    from camN.txt (another self-calibration); camN.txt is the one SOURCE.txt calls the OpenCV model.
  - world frame: a local metric frame (no EPSG); site.toml needs an EPSG code, so 32632 (UTM 32N, the area's
    zone) is written as a nominal label: the products' coordinates are the local frame, NOT UTM.
Steps: site.toml (calibrations, areas) -> `slopewatch pipeline resect --write` per camera (cam1 = left,
cam2 = right: cam2 lies to the right of cam1 looking at the terminus) -> an attitude-only resection with the
reference centres held fixed (8 observations, 3 unknowns: a check with real redundancy) -> sparse tie points
(SIFT on the rectified pair, same-row constraint) for the depth range and as an independent check ->
`slopewatch pipeline surface` at the default precision gate and with a relaxed gate -> sanity checks ->
`slopewatch pipeline orient-pair` (both orientations from the targets and affine-SIFT ties; each target left
out in turn as a check point) -> the surface again with the adjusted orientations ('fit' frame, affine-SIFT
band; with the default island test and with islands kept: the delivered model) -> its band and dense match
against tie points left out of the band -> window correlation at the tie points, the windows slanted about
the neighbouring ties' plane and about the fronto-parallel window.
Writes bench/reports/surface_belvedere.json and .md; scratch files in bench/out/surface_belvedere/.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import tomli_w
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench_common import SHARED_DATA, machine  # noqa: E402

from server.epoch.files import read_image  # noqa: E402
from server.pipeline.feature_band import (  # noqa: E402
    feature_disparities,
    interpolate_disparity,
    neighbour_planes,
)
from server.pipeline.match import MatchParams, match_pair  # noqa: E402
from server.pipeline.rectify import original_to_rectified, rectify_pair, remap_image  # noqa: E402
from server.pipeline.stereo_surface import SurfaceParams, _aoi_mask  # noqa: E402
from shared.config.loader import load_config  # noqa: E402
from shared.config.site import SiteConfig  # noqa: E402
from shared.fsutil import atomic_write_text  # noqa: E402
from shared.geometry.camera import Camera, CameraModel, Pose, camera_from_site  # noqa: E402

DATA = SHARED_DATA / "icepy4d-belvedere"
ASSETS = DATA / "assets"
REPORTS = ROOT / "bench" / "reports"
AOI_FILE = ROOT / "bench" / "data" / "belvedere_aoi.json"
MASKS_FILE = ROOT / "bench" / "data" / "belvedere_masks.json"
BIN = Path(sys.executable).parent / "slopewatch"
# camera centres from the repository's assets/config.yaml (Metashape July model, same local frame; SOURCE.txt)
REF_CENTRES = {"cam1": np.array([151.962, 99.065, 91.643]), "cam2": np.array([309.261, 301.051, 135.008])}
LEFT, RIGHT = "cam1", "cam2"


def camera_txt(path: Path) -> CameraModel:
    """assets/calib/camN.txt: 'w h K(9, row-major) k1 k2 p1 p2 k3' (OpenCV model)."""
    v = [float(x) for x in path.read_text().split()]
    k = np.array(v[2:11]).reshape(3, 3)
    return CameraModel(int(v[0]), int(v[1]), k[0, 0], k[1, 1], k[0, 2], k[1, 2], v[11], v[12], v[13], v[14], v[15])


def image_list(cam: str) -> dict[int, str]:
    rows = (ASSETS / "img" / f"image_list_{cam}.csv").read_text().splitlines()[1:]
    return {int(r.split(",")[0]): r.split(",")[1] for r in rows if r.strip()}


def read_csv(path: Path) -> dict[str, np.ndarray]:
    lines = path.read_text().splitlines()
    return {ln.split(",")[0]: np.array([float(x) for x in ln.split(",")[1:]]) for ln in lines[1:] if ln.strip()}


def run_cli(args: list[str]) -> tuple[int, str, str, float]:
    t0 = time.perf_counter()
    p = subprocess.run([str(BIN), *args], capture_output=True, text=True, cwd=ROOT, check=False)
    return p.returncode, p.stdout, p.stderr.strip(), time.perf_counter() - t0


def attitude_only(cam: Camera, centre: np.ndarray, xyz: np.ndarray, uv: np.ndarray) -> dict[str, Any]:
    """Rotation only, projection centre held at the reference value: residuals with 5 degrees of freedom."""
    r0 = Rotation.from_matrix(cam.pose.r_cw).as_rotvec()

    def resid(rv: np.ndarray) -> np.ndarray:
        c = Camera(cam.model, Pose(centre, Rotation.from_rotvec(rv).as_matrix()))
        out: np.ndarray = (c.project(xyz) - uv).ravel()
        return out

    sol = least_squares(resid, r0, xtol=1e-14, ftol=1e-14)
    res = sol.x - r0
    r = resid(sol.x).reshape(-1, 2)
    return {"residual_px": np.hypot(r[:, 0], r[:, 1]).tolist(), "rms_px": float(np.sqrt(np.mean(np.sum(r**2, 1)))),
            "rotation_change_deg": float(np.degrees(np.linalg.norm(res)))}


def tie_points(rect: Any, left: np.ndarray, right: np.ndarray) -> dict[str, np.ndarray]:
    """SIFT on the rectified pair, candidates on the same row (+-1.5 px), ratio test 0.8 among them."""
    sift = cv2.SIFT.create(20000)
    ka, da = sift.detectAndCompute(left, None)
    kb, db = sift.detectAndCompute(right, None)
    pa = np.array([k.pt for k in ka])
    pb = np.array([k.pt for k in kb])
    pairs = []
    for i in range(len(pa)):
        c = np.where(np.abs(pb[:, 1] - pa[i, 1]) < 1.5)[0]
        if len(c) < 2:
            continue
        dd = np.linalg.norm(db[c] - da[i], axis=1)
        o = np.argsort(dd)
        if dd[o[0]] < 0.8 * dd[o[1]]:
            pairs.append((i, c[o[0]]))
    idx = np.array(pairs)
    a, b = pa[idx[:, 0]], pb[idx[:, 1]]
    depth = rect.focal_px * rect.baseline_m / (a[:, 0] - b[:, 0] - rect.doffs_px)
    k = rect.k_rect("left")
    dirs = np.column_stack([(a[:, 0] - k[0, 2]) / k[0, 0], (a[:, 1] - k[1, 2]) / k[1, 1], np.ones(len(a))])
    xyz = rect.left.pose.centre_m + (dirs @ rect.r_cw_rect.T) * depth[:, None]
    ok = depth > 0
    return {"rect_left": a[ok], "depth_m": depth[ok], "xyz": xyz[ok], "features": np.array([len(pa), len(pb)])}


def inside(poly: np.ndarray, uv: np.ndarray) -> np.ndarray:
    p = poly.astype(np.float32)
    return np.array([cv2.pointPolygonTest(p, (float(x), float(y)), False) >= 0 for x, y in uv], bool)


def pct(v: np.ndarray, qs: tuple[int, ...] = (5, 25, 50, 75, 95)) -> dict[str, float]:
    return {f"p{q}": round(float(np.percentile(v, q)), 3) for q in qs} if len(v) else {}


def surface_run(site: Path, left: Path, right: Path, out: Path, gate: float | None, frame: str = "centre",
                band: str = "pyramid", island_min_px: int | None = None) -> dict[str, Any]:
    if out.exists():
        shutil.rmtree(out)
    args = ["pipeline", "surface", "--site", str(site), "--left", str(left), "--right", str(right),
            "--left-camera", LEFT, "--right-camera", RIGHT, "--out", str(out), "--json",
            "--rectify-frame", frame, "--band", band, "--formats", "ply,las,txt"]
    if gate is not None:
        args += ["--max-median-sigma-px", str(gate)]
    if island_min_px is not None:
        args += ["--island-min-px", str(island_min_px)]
    rc, stdout, stderr, wall = run_cli(args)
    row: dict[str, Any] = {"name": out.name, "rectify_frame": frame, "band": band,
                           "max_median_sigma_px": gate if gate is not None else 0.2, "exit": rc,
                           "island_min_px": island_min_px if island_min_px is not None else 200,
                           "wall_s": round(wall, 2), "message": stderr}
    if rc == 0:
        rep = json.loads(stdout)
        row.update({k: rep[k] for k in ("points", "coverage", "qc", "timings_s")})
    return row


def dense_checks(cloud_txt: Path, left: Camera, rect: Any, depth_range: tuple[float, float], tie_left_px: np.ndarray,
                 tie_depth_m: np.ndarray, targets: dict[str, np.ndarray]) -> dict[str, Any]:
    """Dense points against the search limits, tie points within 3 px (rectified left) and the targets."""
    xyz = np.loadtxt(cloud_txt, comments=("#", "//"))[:, :3]
    depth = (xyz - left.pose.centre_m) @ rect.r_cw_rect[:, 2]
    near, far = depth_range
    lo, hi = far * 1.05, near * 0.95  # the limits the surface stage searches (stereo_surface.py)
    at_far = float(np.mean(np.abs(depth - lo) < 0.02 * lo))
    at_near = float(np.mean(np.abs(depth - hi) < 0.02 * hi))
    # dense vs tie points: dense points within 3 px of a tie point in the rectified left image
    uv = original_to_rectified(rect, "left", left.project(xyz))
    tree = cKDTree(uv)
    diffs = []
    for p, d in zip(tie_left_px, tie_depth_m, strict=True):
        nb = tree.query_ball_point(p, 3.0)
        if nb:
            diffs.append(float(np.median(depth[nb])) - float(d))
    # targets vs the model: dense points within 5 m (map view) of each target
    near_t = {}
    xy_tree = cKDTree(xyz[:, :2])
    for lab, t in targets.items():
        nb = xy_tree.query_ball_point(t[:2], 5.0)
        near_t[lab] = ({"points_within_5m": len(nb), "dz_median_m": round(float(np.median(xyz[nb, 2] - t[2])), 3)}
                       if nb else {"points_within_5m": 0})
    dd = np.array(diffs)
    return {
        "dense_rect_depth_m": pct(depth), "dense_z_m": pct(xyz[:, 2]),
        "search_limits_rect_depth_m": [round(hi, 2), round(lo, 2)],
        "fraction_at_far_search_limit": round(at_far, 4), "fraction_at_near_search_limit": round(at_near, 4),
        "tie_points_with_dense_neighbours": len(dd),
        "dense_minus_tie_depth_m": pct(dd) if len(dd) else {},
        "dense_minus_tie_abs_median_m": round(float(np.median(np.abs(dd))), 3) if len(dd) else None,
        "targets_vs_model": near_t,
    }


def orient_pair_runs(site: Path, work: Path, img_paths: dict[str, Path], labels: list[str]) -> dict[str, Any]:
    """`pipeline orient-pair` with every target (written into a copy of site.toml), then leaving each out."""
    args = ["pipeline", "orient-pair", "--left-camera", LEFT, "--right-camera", RIGHT,
            "--left", str(img_paths[LEFT]), "--right", str(img_paths[RIGHT]),
            "--gcps", str(ASSETS / "targets" / "target_world.csv"),
            "--left-points", str(work / f"{LEFT}_targets_1200px.csv"),
            "--right-points", str(work / f"{RIGHT}_targets_1200px.csv"), "--json"]
    pair_site = work / "site_pair.toml"
    shutil.copy(site, pair_site)
    rc, out, err, wall = run_cli([*args, "--site", str(pair_site), "--write", "--ties-out", str(work / "ties.txt")])
    if rc != 0:
        raise SystemExit(f"orient-pair failed: {err}")
    result: dict[str, Any] = {"all": json.loads(out), "seconds": round(wall, 2), "site": str(pair_site),
                              "checks": []}
    for lab in labels:
        rc, out, err, wall = run_cli([*args, "--site", str(site), "--check", lab])
        if rc != 0:
            raise SystemExit(f"orient-pair --check {lab} failed: {err}")
        rep = json.loads(out)
        result["checks"].append({**rep["check_points"][0], "seconds": round(wall, 2),
                                 "baseline_m": rep["baseline_m"]})
    return result


def local_slopes(left_px: np.ndarray, disp: np.ndarray, k: int = 8) -> np.ndarray:
    """(N, 2) disparity slopes along x and y per tie point: the plane of its k nearest other ties."""
    _, idx = cKDTree(left_px).query(left_px, k + 1)
    return neighbour_planes(left_px, disp, idx[:, 1:])[:, 1:]


def window_correlation(gl: np.ndarray, gr: np.ndarray, left_px: np.ndarray, disp: np.ndarray,
                       radius: int = 5, wrong_px: float = 10.0) -> dict[str, Any]:
    """ZNCC of (2r+1)^2 windows at tie points: at the tie's disparity and at +-wrong_px, best of 81 slants.

    The slant (a, b) stretches and shears the right window (d + a dx + b dy). Slants span +-0.8 px/px about
    the plane of the neighbouring ties ('local'), and about the fronto-parallel window ('fronto'): in this
    pair the disparity changes by about -1.3 px per px along x and +2 along y, outside the fronto span.
    """
    from scipy.ndimage import map_coordinates

    dy, dx = np.mgrid[-radius:radius + 1, -radius:radius + 1].astype(float)
    dx, dy = dx.ravel(), dy.ravel()
    lx = left_px[:, 0:1] + dx[None, :]
    ly = left_px[:, 1:2] + dy[None, :]
    grf = gr.astype(float)  # once: the right picture is sampled 3 x 81 times per centre
    lv = map_coordinates(gl.astype(float), [ly, lx], order=1)
    lv = lv - lv.mean(1, keepdims=True)
    span = np.linspace(-0.8, 0.8, 9)
    slopes = local_slopes(left_px, disp)

    def best(d: np.ndarray, centre: np.ndarray) -> np.ndarray:
        out = np.full(len(d), -1.0)
        for a in span:
            for b in span:
                sa, sb = centre[:, 0:1] + a, centre[:, 1:2] + b
                rx = lx - (d[:, None] + sa * dx[None, :] + sb * dy[None, :])
                rv = map_coordinates(grf, [ly, rx], order=1)
                rv = rv - rv.mean(1, keepdims=True)
                den = np.sqrt((lv * lv).sum(1) * (rv * rv).sum(1))
                z = np.where(den > 1e-6, (lv * rv).sum(1) / np.maximum(den, 1e-12), -1.0)
                out = np.maximum(out, z)
        return out

    result: dict[str, Any] = {"ties": len(disp), "window_px": 2 * radius + 1, "wrong_offset_px": wrong_px,
                              "tie_slope_x": pct(slopes[:, 0], (10, 50, 90)),
                              "tie_slope_y": pct(slopes[:, 1], (10, 50, 90))}
    for name, centre in (("local", slopes), ("fronto", np.zeros_like(slopes))):
        true_z = best(disp, centre)
        wrong_z = np.maximum(best(disp - wrong_px, centre), best(disp + wrong_px, centre))
        result[name] = {"zncc_true": pct(true_z, (10, 25, 50, 75, 90)),
                        "zncc_wrong": pct(wrong_z, (10, 25, 50, 75, 90)),
                        "true_beats_wrong": round(float(np.mean(true_z > wrong_z)), 3),
                        "true_above_0.8": round(float(np.mean(true_z > 0.8)), 3)}
    return result


def held_out_ties(rect: Any, left: np.ndarray, right: np.ndarray, aoi_px: list[np.ndarray],
                  depth_range: tuple[float, float], folds: int = 5) -> dict[str, Any]:
    """The features band and the dense match (islands kept) against tie points left out of the band.

    The same stages as `pipeline surface --band features --island-min-px 0` (feature_disparities, then
    match_pair in the residual domain), with every folds-th tie point left out of the interpolation in turn;
    a left-out tie is compared with the band at its pixel and with the median of the dense disparities
    within 2 px. The ties are the most distinctive points of the pair, often on the ice cliff's top edge.
    """
    params = SurfaceParams()
    aoi = _aoi_mask(rect, aoi_px)
    assert aoi is not None
    roi = cv2.dilate(aoi.astype(np.uint8), np.ones((33, 33), np.uint8)) > 0
    near, far = depth_range
    d_hi, d_lo = rect.disparity_for_depth(near * 0.95), rect.disparity_for_depth(far * 1.05)
    rl, rr = remap_image(left, rect.map_left), remap_image(right, rect.map_right)
    pts, disp = feature_disparities(rect, left, right, d_lo, d_hi, roi)
    mp = MatchParams(segment_min_px=None)
    fold = np.arange(len(disp)) % folds
    band_err, dense_err, band_at_dense, measured = [], [], [], []
    for f in range(folds):
        out = fold == f
        pred = interpolate_disparity(pts[~out], disp[~out], (rect.height_px, rect.width_px))
        res = match_pair(rl, rr, d_lo, d_hi, mp, predicted_px=pred, margin_px=params.feature_margin_px, roi=roi)
        measured.append(float((res.measured & aoi).sum() / aoi.sum()))
        for (x, y), d in zip(pts[out], disp[out], strict=True):
            c, r = round(float(x)), round(float(y))
            e = float(pred[r, c] - d)
            band_err.append(e)
            near_d = res.disparity_px[max(0, r - 2):r + 3, max(0, c - 2):c + 3]
            near_d = near_d[np.isfinite(near_d)]
            if near_d.size:
                dense_err.append(float(np.median(near_d)) - d)
                band_at_dense.append(e)
    depth = rect.focal_px * rect.baseline_m / (disp - rect.doffs_px)
    m_per_px = float(np.median(depth ** 2 / (rect.focal_px * rect.baseline_m)))  # dZ/dd at the ties
    ab = np.abs(np.array(band_err))
    ad, abd = np.abs(np.array(dense_err)), np.abs(np.array(band_at_dense))
    return {"ties": len(disp), "folds": folds, "depth_per_px_m": round(m_per_px, 4),
            "measured_fraction": round(float(np.mean(measured)), 4),
            "band_abs_error_px": pct(ab, (50, 75, 90)),
            "ties_with_dense_points": len(ad),
            "dense_abs_error_px": pct(ad, (50, 75, 90)) if len(ad) else {},
            "band_abs_error_at_those_px": pct(abd, (50, 75, 90)) if len(abd) else {},
            "dense_signed_error_median_px": round(float(np.median(dense_err)), 3) if dense_err else None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epoch", type=int, default=0)
    ap.add_argument("--relaxed-gate-px", type=float, default=1.0,
                    help="--max-median-sigma-px of the second surface run (the default gate is 0.2 px)")
    ap.add_argument("--work", type=Path, default=ROOT / "bench" / "out" / "surface_belvedere")
    args = ap.parse_args()
    t_all = time.perf_counter()
    work: Path = args.work
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    images = {c: image_list(c)[args.epoch] for c in (LEFT, RIGHT)}
    img_paths = {c: ASSETS / "img" / c / images[c] for c in images}
    world = read_csv(ASSETS / "targets" / "target_world.csv")
    # targets per camera and epoch (what the epoch choice rests on)
    availability = {c: {str(e): sorted(read_csv(ASSETS / "targets" / f"{Path(n).stem}.csv"))
                        for e, n in image_list(c).items()} for c in (LEFT, RIGHT)}

    size = read_image(img_paths[LEFT], "left picture").shape[1::-1]
    cams: dict[str, Any] = {}
    scaled_uv: dict[str, dict[str, np.ndarray]] = {}
    factor = 0.0
    for c in (LEFT, RIGHT):
        full = camera_txt(ASSETS / "calib" / f"{c}.txt")
        factor = full.width_px / size[0]
        m = full.scaled(1.0 / factor)
        assert (m.width_px, m.height_px) == tuple(size), (m.width_px, m.height_px, size)
        cams[c] = {"station_id": c, "camera_id": "eos2000d", "width_px": m.width_px, "height_px": m.height_px,
                   "fx_px": m.fx_px, "fy_px": m.fy_px, "cx_px": m.cx_px, "cy_px": m.cy_px,
                   "k1": m.k1, "k2": m.k2, "k3": m.k3, "p1": m.p1, "p2": m.p2}
        full_uv = read_csv(ASSETS / "targets" / f"{Path(images[c]).stem}.csv")
        scaled_uv[c] = {k: (v + 0.5) / factor - 0.5 for k, v in full_uv.items()}
        (work / f"{c}_targets_{size[0]}px.csv").write_text(
            "label,x,y\n" + "".join(f"{k},{v[0]:.4f},{v[1]:.4f}\n" for k, v in sorted(scaled_uv[c].items())))
    aoi = json.loads(AOI_FILE.read_text())
    masks = json.loads(MASKS_FILE.read_text())
    assert tuple(aoi["image_size"]) == tuple(size) == tuple(masks["image_size"])
    site_data: dict[str, Any] = {
        "format_version": 1, "site_id": "belvedere", "crs_epsg": 32632, "depth_range_m": [100.0, 1000.0],
        "cameras": cams,
        "stable_areas": [{"name": n, "camera": c, "vertices_px": [[float(x), float(y)] for x, y in poly]}
                         for c, polys in masks["cameras"].items() for n, poly in polys.items()],
        "areas_of_interest": [{"name": "glacier_terminus", "camera": aoi["camera"],
                               "vertices_px": [[float(x), float(y)] for x, y in aoi["glacier_terminus"]]}],
        "control_points": [{"id": k.lower(), "description": f"target {k}",
                            "x_m": float(v[0]), "y_m": float(v[1]), "z_m": float(v[2])}
                           for k, v in sorted(world.items())],
    }
    site = work / "site.toml"
    site.write_bytes(tomli_w.dumps(site_data).encode())

    # 1. resection of each camera (the CLI, written into site.toml)
    resection: dict[str, Any] = {}
    for c in (LEFT, RIGHT):
        rc, out, err, wall = run_cli(["pipeline", "resect", "--site", str(site), "--camera", c,
                                      "--gcps", str(ASSETS / "targets" / "target_world.csv"),
                                      "--image-points", str(work / f"{c}_targets_{size[0]}px.csv"),
                                      "--write", "--json"])
        if rc != 0:
            raise SystemExit(f"resection of {c} failed: {err}")
        r = json.loads(out)
        r.pop("written", None)
        centre = np.array(r["centre_m"])
        r["centre_minus_reference_m"] = (centre - REF_CENTRES[c]).round(3).tolist()
        r["centre_distance_to_reference_m"] = round(float(np.linalg.norm(centre - REF_CENTRES[c])), 3)
        r["seconds"] = round(wall, 2)
        resection[c] = r
    cfg = load_config(site, SiteConfig)
    cam = {c: camera_from_site(cfg.cameras[c]) for c in (LEFT, RIGHT)}
    for c in (LEFT, RIGHT):
        labs = sorted(set(world) & set(scaled_uv[c]))
        chk = attitude_only(cam[c], REF_CENTRES[c], np.array([world[k] for k in labs]),
                            np.array([scaled_uv[c][k] for k in labs]))
        resection[c]["with_reference_centre"] = {"labels": labs, **chk}
        dist = {k: round(float(np.linalg.norm(world[k] - cam[c].pose.centre_m)), 1) for k in labs}
        resection[c]["target_range_m"] = dist
    baseline = float(np.linalg.norm(cam[RIGHT].pose.centre_m - cam[LEFT].pose.centre_m))
    ref_baseline = float(np.linalg.norm(REF_CENTRES[RIGHT] - REF_CENTRES[LEFT]))
    axes = float(np.degrees(np.arccos(np.clip(cam[LEFT].pose.r_cw[:, 2] @ cam[RIGHT].pose.r_cw[:, 2], -1, 1))))

    # 2. rectified geometry, where the targets land, sparse tie points
    rect = rectify_pair(cam[LEFT], cam[RIGHT])
    t_xyz = np.array([world[k] for k in sorted(world)])
    tgt_rect = {s: original_to_rectified(rect, s, cam[c].project(t_xyz)).round(1).tolist()
                for s, c in (("left", LEFT), ("right", RIGHT))}
    tgt_depth = ((t_xyz - cam[LEFT].pose.centre_m) @ rect.r_cw_rect[:, 2]).round(1).tolist()
    gl = remap_image(read_image(img_paths[LEFT], "left picture", gray=True), rect.map_left)
    gr = remap_image(read_image(img_paths[RIGHT], "right picture", gray=True), rect.map_right)
    t0 = time.perf_counter()
    ties = tie_points(rect, gl, gr)
    t_ties = time.perf_counter() - t0
    aoi_rect = original_to_rectified(rect, "left", np.array(aoi["glacier_terminus"], float))
    tie_in = inside(aoi_rect, ties["rect_left"])
    d_in = ties["depth_m"][tie_in]
    # depth range: near from the targets at the terminus foot (the nearest ground of the area of interest),
    # far from the tie points inside the area (95th percentile: the row-constrained matches hold outliers)
    near_targets = min(v for k, v in zip(sorted(world), tgt_depth, strict=True) if k != "F12")
    depth_range = (round(0.9 * near_targets, 1), round(float(np.percentile(d_in, 95)), 1))
    site_data = {**tomllib.loads(site.read_text()), "depth_range_m": list(depth_range)}
    site.write_bytes(tomli_w.dumps(site_data).encode())
    load_config(site, SiteConfig)

    # 3. the surface stage: default gate, then the relaxed gate
    runs = [surface_run(site, img_paths[LEFT], img_paths[RIGHT], work / "surface_default_gate", None),
            surface_run(site, img_paths[LEFT], img_paths[RIGHT], work / "surface_relaxed_gate",
                        args.relaxed_gate_px)]
    # diagnostic: the interquartile depth of the tie points only (a one-level coarse pass, 4x narrower range)
    iqr = (round(float(np.percentile(d_in, 25)), 1), round(float(np.percentile(d_in, 75)), 1))
    site_iqr = work / "site_iqr.toml"
    site_iqr.write_bytes(tomli_w.dumps({**site_data, "depth_range_m": list(iqr)}).encode())
    diag = surface_run(site_iqr, img_paths[LEFT], img_paths[RIGHT], work / "surface_iqr_range", args.relaxed_gate_px)
    diag["depth_range_m"] = list(iqr)
    runs.append(diag)
    checks = None
    for run, name, rng in ((runs[1], "surface_relaxed_gate", depth_range), (diag, "surface_iqr_range", iqr)):
        if run["exit"] == 0:
            checks = {"run": name, **dense_checks(work / name / "cloud.txt", cam[LEFT], rect, rng,
                                                  ties["rect_left"][tie_in], ties["depth_m"][tie_in], world)}
            break
    # 4. the convergent-pair options: SIFT-guided band (residual search), then also the 'fit' rectified frame
    for frame, band, gate in (("centre", "features", args.relaxed_gate_px), ("fit", "features", None),
                              ("fit", "features", args.relaxed_gate_px)):
        name = f"surface_{band}_{frame}_{'default' if gate is None else 'relaxed'}_gate"
        run = surface_run(site, img_paths[LEFT], img_paths[RIGHT], work / name, gate, frame, band)
        if run["exit"] == 0:  # the rectified axis is the same in both frames: the checks use the centred one
            run["checks"] = dense_checks(work / name / "cloud.txt", cam[LEFT], rect, depth_range,
                                         ties["rect_left"][tie_in], ties["depth_m"][tie_in], world)
        runs.append(run)
    # 5. both orientations adjusted together (targets + affine-SIFT ties), targets left out in turn; the
    # surface again with the adjusted orientations; how well windows correlate at the tied points
    pair = orient_pair_runs(site, work, img_paths, sorted(world))
    pcfg = load_config(Path(pair["site"]), SiteConfig)
    pcam = {c: camera_from_site(pcfg.cameras[c]) for c in (LEFT, RIGHT)}
    prect = rectify_pair(pcam[LEFT], pcam[RIGHT], frame="fit")
    tie_xyz = np.loadtxt(work / "ties.txt", comments=("#", "//"))[:, :3]
    t_l = original_to_rectified(prect, "left", pcam[LEFT].project(tie_xyz))
    t_r = original_to_rectified(prect, "right", pcam[RIGHT].project(tie_xyz))
    aoi_fit = original_to_rectified(prect, "left", np.array(aoi["glacier_terminus"], float))
    in_aoi = inside(aoi_fit, t_l)
    tie_depth = (tie_xyz - pcam[LEFT].pose.centre_m) @ prect.r_cw_rect[:, 2]
    # the surface with the adjusted orientations: the default island test, then islands kept (the delivered run)
    for islands, name in ((None, "surface_adjusted_fit_relaxed_gate"),
                          (0, "surface_adjusted_fit_relaxed_gate_islands_kept")):
        run = surface_run(Path(pair["site"]), img_paths[LEFT], img_paths[RIGHT], work / name, args.relaxed_gate_px,
                          "fit", "features", islands)
        run["orientation"] = "orient-pair"
        if run["exit"] == 0:  # checked against the adjusted ties (not independent: the band is made of them)
            run["checks"] = dense_checks(work / name / "cloud.txt", pcam[LEFT], prect, depth_range, t_l[in_aoi],
                                         tie_depth[in_aoi], world)
        runs.append(run)
    colour = {c: read_image(img_paths[c], f"{c} picture") for c in (LEFT, RIGHT)}
    pair["held_out"] = held_out_ties(prect, colour[LEFT], colour[RIGHT], [np.array(aoi["glacier_terminus"], float)],
                                     depth_range)
    pgl = remap_image(read_image(img_paths[LEFT], "left picture", gray=True), prect.map_left)
    pgr = remap_image(read_image(img_paths[RIGHT], "right picture", gray=True), prect.map_right)
    pair["ties_in_aoi"] = int(in_aoi.sum())
    pair["tie_depth_in_aoi_m"] = pct(tie_depth[in_aoi])
    pair["window_correlation"] = window_correlation(pgl, pgr, t_l[in_aoi], t_l[in_aoi, 0] - t_r[in_aoi, 0])
    fit = rectify_pair(cam[LEFT], cam[RIGHT], frame="fit")
    fit_tgt = {s: original_to_rectified(fit, s, cam[c].project(t_xyz)) for s, c in (("left", LEFT), ("right", RIGHT))}
    fit_inside = [bool(all(0 <= u[0] <= fit.width_px - 1 and 0 <= u[1] <= fit.height_px - 1 for u in (a, b)))
                  for a, b in zip(fit_tgt["left"], fit_tgt["right"], strict=True)]

    report = {
        "bench": "surface_belvedere", "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": machine(opencv=cv2.__version__, numpy=np.__version__),
        "inputs": {"data": str(DATA.relative_to(ROOT.parent)), "epoch": args.epoch, "left": images[LEFT],
                   "right": images[RIGHT], "image_px": list(size), "calibration": "assets/calib/cam1.txt, cam2.txt",
                   "scale_factor": factor, "scaling": "u' = (u + 0.5) / f - 0.5 (targets and principal point)",
                   "aoi": str(AOI_FILE.relative_to(ROOT)), "stable_areas": str(MASKS_FILE.relative_to(ROOT)),
                   "crs_note": "local metric frame of the data; EPSG 32632 written as a nominal label only",
                   "targets_per_image": availability},
        "resection": resection,
        "geometry": {"baseline_m": round(baseline, 3), "reference_baseline_m": round(ref_baseline, 3),
                     "angle_between_optical_axes_deg": round(axes, 2),
                     "rectified": {"size_px": [rect.width_px, rect.height_px], "focal_px": round(rect.focal_px, 2),
                                   "doffs_px": round(rect.doffs_px, 2)},
                     "targets_rectified_px": {"labels": sorted(world), **tgt_rect},
                     "targets_rect_depth_m": tgt_depth,
                     "fit_frame": {"size_px": [fit.width_px, fit.height_px],
                                   "targets_px": {s: v.round(1).tolist() for s, v in fit_tgt.items()},
                                   "targets_inside_both": dict(zip(sorted(world), fit_inside, strict=True))}},
        "tie_points": {"features_left_right": ties["features"].tolist(), "matches": len(ties["depth_m"]),
                       "in_aoi": int(tie_in.sum()), "depth_in_aoi_m": pct(d_in), "seconds": round(t_ties, 2)},
        "depth_range_m": list(depth_range),
        "surface_runs": runs, "sanity": checks, "orient_pair": pair,
        "total_s": round(time.perf_counter() - t_all, 1),
    }
    report["conclusion"] = conclusion(report)
    REPORTS.mkdir(exist_ok=True)
    atomic_write_text(REPORTS / "surface_belvedere.json", json.dumps(report, indent=1) + "\n")
    atomic_write_text(REPORTS / "surface_belvedere.md", markdown(report))
    print(markdown(report))
    return 0


def conclusion(r: dict[str, Any]) -> list[str]:
    """What the numbers say (no valid surface unless the dense points agree with the tie points)."""
    res, s = r["resection"], r["sanity"]
    out = [f"- Resection works on 4 targets per camera (free RMS {res[LEFT]['rms_px']:.2f} / "
           f"{res[RIGHT]['rms_px']:.2f} px), but with 2 redundant observations and three of the four targets "
           "within 20 m of each other these residuals say little; cam1's centre is "
           f"{res[LEFT]['centre_distance_to_reference_m']} m from the reference, cam2's "
           f"{res[RIGHT]['centre_distance_to_reference_m']} m, and holding cam2 at the reference centre leaves "
           f"{res[RIGHT]['with_reference_centre']['rms_px']:.1f} px RMS (cam1: "
           f"{res[LEFT]['with_reference_centre']['rms_px']:.2f} px)."]
    ok = [run for run in r["surface_runs"] if run["exit"] == 0 and run.get("band", "pyramid") == "pyramid"]
    if s and (s["fraction_at_far_search_limit"] > 0.5 or (s["dense_minus_tie_abs_median_m"] or 0.0) > 5.0):
        ok = [run for run in ok if run["name"] == s["run"]]
        out.append("- Baseline (centred frame, pyramid band): NO valid glacier surface: the site-range run at the "
                   f"default gate is refused ({r['surface_runs'][0]['message']}); with the relaxed gate, "
                   f"{s['run']} writes {ok[-1]['points']} points "
                   f"({ok[-1]['qc']['measured_fraction_of_overlap']:.3f} of the area measured) but puts "
                   f"{100 * s['fraction_at_far_search_limit']:.1f} % of its points at the far search limit and "
                   f"disagrees with the tie points by a median {s['dense_minus_tie_abs_median_m']} m: artefacts, "
                   "not terrain.")
        out.append(f"- What blocks it: a {r['geometry']['angle_between_optical_axes_deg']} deg convergent, "
                   f"{r['geometry']['baseline_m']:.0f} m baseline pair at ~140-360 m range (B/Z ~ 1-2) with 24 vs "
                   "35 mm lenses: the glacier face is foreshortened very differently in the two views, window "
                   "matching (SGBM) fails (median sigma ~0.53 px, LR rejection ~0.3-0.4) and the coarse pass "
                   "of the site depth range runs at 1/16 scale (disparity span > 640 px). In the centred frame the "
                   "targets fall outside the rectified images (left rows > 800, right x < 0).")
    elif ok:
        out.append(f"- Surface written: {ok[-1]['points']} points; check the sanity numbers above.")
    else:
        out.append("- The pyramid band (centred frame) wrote no products: see the messages above.")
    new = [run for run in r["surface_runs"] if run.get("band") == "features"]
    fit = r["geometry"]["fit_frame"]
    held = [k for k, v in fit["targets_inside_both"].items() if v]
    out.append(f"- `--rectify-frame fit` ({fit['size_px'][0]} x {fit['size_px'][1]} px) holds {len(held)} of "
               f"{len(fit['targets_inside_both'])} targets in both rectified images ({', '.join(held)}), so the "
               "terminus and its targets are in the matched frame now.")
    for run in new:
        if run["exit"] != 0:
            out.append(f"- {run['name']}: refused ({run['message']}).")
            continue
        q, c = run["qc"], run["checks"]
        tv = c["targets_vs_model"]
        out.append(f"- {run['name']}: {q['feature_matches']} affine-SIFT ties for the band, {run['points']} points, "
                   f"{q['measured_fraction_of_overlap']:.3f} of the area measured, median sigma "
                   f"{q['median_sigma_px']:.2f} px, LR rejection {q['lr_rejected_fraction']:.2f}; dense minus tie "
                   f"depth median |diff| {c['dense_minus_tie_abs_median_m']} m over "
                   f"{c['tie_points_with_dense_neighbours']} tie points (not independent: the band is made of "
                   "such matches); dense points within 5 m of the targets: "
                   + ", ".join(f"{k} {v['points_within_5m']}" for k, v in sorted(tv.items())) + ".")
    op = r.get("orient_pair")
    if op:
        a, w = op["all"], op["window_correlation"]
        near = [c for c in op["checks"] if c["range_m"] < 300]
        far = [c for c in op["checks"] if c["range_m"] >= 300]
        out.append(f"- Orientation: adjusting both cameras with {a['tie_points']['used']} affine-SIFT ties brings the "
                   f"median row error of tied points from {a['row_error_px']['before']:.2f} to "
                   f"{a['row_error_px']['after']:.2f} px; targets left out come back within "
                   + ", ".join(f"{c['label']} {100 * c['error_3d_m']:.1f} cm" for c in near)
                   + " at 140-150 m" + "".join(f"; {c['label']} (the lone far target, {c['range_m']:.0f} m, "
                                              f"extrapolated from three targets within 20 m) {c['error_3d_m']:.1f} m"
                                              for c in far) + ".")
    delivered = [run for run in r["surface_runs"] if run["name"].endswith("islands_kept")]
    if op and delivered and delivered[0]["exit"] == 0:
        run, h, w = delivered[0], op["held_out"], op["window_correlation"]
        q, loc, fro = run["qc"], w["local"], w["fronto"]
        mpp = h["depth_per_px_m"]
        out.append(f"- **Surface model written** (adjusted orientations, `--rectify-frame fit --band features "
                   f"--island-min-px 0`): {run['points']} points over {100 * q['measured_fraction_of_overlap']:.1f} % "
                   f"of the area of interest (the ice cliff; the debris does not match), slope grid "
                   f"{q['cell_m']:.2f} m cells, {100 * q['slope_grid_coverage']:.1f} % filled, median sigma "
                   f"{q['median_sigma_px']:.2f} px. With the default island test (200 px) the matches are too "
                   f"scattered and the epoch is refused.")
        out.append(f"- Its accuracy against {h['ties']} tie points left out of the band in turn ({h['folds']} folds; "
                   f"1 px is {100 * mpp:.1f} cm of depth there): the band alone is off by a median "
                   f"{h['band_abs_error_px']['p50']} px ({100 * mpp * h['band_abs_error_px']['p50']:.0f} cm); at the "
                   f"{h['ties_with_dense_points']} ties with dense points within 2 px, the dense match is off by "
                   f"{h['dense_abs_error_px'].get('p50')} px (p75 {h['dense_abs_error_px'].get('p75')}) where the "
                   f"band is off by {h['band_abs_error_at_those_px'].get('p50')} px: on this pair the window "
                   "matcher measures the cliff about as well as the tie points' interpolation, no better. Both "
                   "figures hold the ties' own error along the rows: a keypoint found at different scales in "
                   "views foreshortened this differently moves along its ray, which the adjustment cannot see, "
                   "so they bound the model's error rather than measure it.")
        out.append(f"- Windows do correlate on this pair once slanted to the surface: the disparity changes by "
                   f"{w['tie_slope_x']['p50']} px per px along x and {w['tie_slope_y']['p50']} along y (the right "
                   f"view is foreshortened about {1 - w['tie_slope_x']['p50']:.1f}x); slanted about the neighbouring "
                   f"ties' plane, 11 x 11 px windows reach a median ZNCC of {loc['zncc_true']['p50']} at the ties "
                   f"and beat +-{w['wrong_offset_px']:.0f} px at {100 * loc['true_beats_wrong']:.0f} % of them, "
                   f"against {fro['zncc_true']['p50']} and {100 * fro['true_beats_wrong']:.0f} % for slants about "
                   "the fronto-parallel window (the span the earlier reports tried, which led them to conclude that "
                   "no window matcher could work here). The dense matcher gets the slant from the band's warp; "
                   "over the debris, a few pixels per stone at 1/5 size, its matches fail the left-right and "
                   "neighbour tests.")
    elif new:
        out.append("- Still NO dense glacier surface: see the refusals above. What is delivered on this pair is "
                   "the sparse model: the adjusted tie points (`ties.txt`).")
    return out


def markdown(r: dict[str, Any]) -> str:
    m, i, g = r["machine"], r["inputs"], r["geometry"]
    lines = [
        "# Surface model from the real fixed stereo pair (icepy4d-belvedere, one epoch)", "",
        f"Machine: {m['cpus']} CPUs ({m['cpu']}), {m['platform']}, Python {m['python']}, OpenCV {m['opencv']}. "
        f"Run {r['date']}, {r['total_s']} s in all (`bench/surface_belvedere.py`).", "",
        f"Inputs: epoch {i['epoch']}, left {i['left']} (cam1), right {i['right']} (cam2), {i['image_px'][0]} x "
        f"{i['image_px'][1]} px; calibration {i['calibration']} scaled by 1/{i['scale_factor']:.2f} "
        f"({i['scaling']}); area of interest `{i['aoi']}`, stable areas `{i['stable_areas']}`. "
        f"CRS: {i['crs_note']}.", "",
        "Targets per image: " + "; ".join(f"{c}: " + ", ".join(f"e{e} {len(v)}" for e, v in t.items())
                                          for c, t in i["targets_per_image"].items())
        + " (cam1 epochs 1-3 miss F11: only epoch 0 has the 4 targets resection needs).", "",
        "## Resection (`slopewatch pipeline resect`, 4 targets, 6 unknowns: 2 redundant observations)", "",
        "| camera | target | range m | residual px (free) | residual px (reference centre held) |",
        "|---|---|---:|---:|---:|",
    ]
    for c, res in r["resection"].items():
        fixed = dict(zip(res["with_reference_centre"]["labels"], res["with_reference_centre"]["residual_px"],
                         strict=True))
        for p in res["points"]:
            lines.append(f"| {c} | {p['label']} | {res['target_range_m'][p['label']]} | {p['residual_px']:.3f} | "
                         f"{fixed[p['label']]:.3f} |")
    lines.append("")
    for c, res in r["resection"].items():
        a = res["attitude_deg"]
        lines.append(f"- {c}: centre {np.round(res['centre_m'], 3).tolist()} m, omega/phi/kappa "
                     f"{a['omega']:.3f}/{a['phi']:.3f}/{a['kappa']:.3f} deg, RMS {res['rms_px']:.3f} px; "
                     f"minus the reference centre {res['centre_minus_reference_m']} m "
                     f"({res['centre_distance_to_reference_m']} m). With the reference centre held: RMS "
                     f"{res['with_reference_centre']['rms_px']:.3f} px, attitude moves "
                     f"{res['with_reference_centre']['rotation_change_deg']:.4f} deg.")
    lines += [f"- baseline {g['baseline_m']} m (reference centres: {g['reference_baseline_m']} m); optical axes "
              f"{g['angle_between_optical_axes_deg']} deg apart.", "",
              "## Rectified geometry and sparse tie points", "",
              f"Rectified {g['rectified']['size_px']} px, f {g['rectified']['focal_px']} px, disparity offset "
              f"{g['rectified']['doffs_px']} px. Targets {g['targets_rectified_px']['labels']} land at left "
              f"{g['targets_rectified_px']['left']} and right {g['targets_rectified_px']['right']} rectified px "
              f"(depth {g['targets_rect_depth_m']} m).", ""]
    t = r["tie_points"]
    lines += [f"SIFT on the rectified pair (same row +-1.5 px, ratio 0.8): {t['matches']} matches, {t['in_aoi']} "
              f"in the area of interest; their depth {t['depth_in_aoi_m']} m ({t['seconds']} s). Depth range used: "
              f"{r['depth_range_m']} m (near: 0.9 x the nearest terminus target; far: 95th percentile of the tie "
              "points in the area).", "", "## Surface (`slopewatch pipeline surface`)", "",
              "| frame / band | depth range m | gate px | exit | points | measured fraction | slope cells filled "
              "| median sigma px | LR rejected | tie matches | wall s | message |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for run in r["surface_runs"]:
        rng = run.get("depth_range_m", r["depth_range_m"])
        fb = f"{run.get('rectify_frame', 'centre')} / {run.get('band', 'pyramid')}"
        fb += " / adjusted" if run.get("orientation") == "orient-pair" else ""
        fb += " / islands kept" if run.get("island_min_px") == 0 else ""
        if run["exit"] == 0:
            q = run["qc"]
            lines.append(f"| {fb} | {rng} | {run['max_median_sigma_px']} | 0 | {run['points']} | "
                         f"{q['measured_fraction_of_overlap']:.3f} | {q['slope_grid_coverage']:.3f} | "
                         f"{q['median_sigma_px']:.3f} | {q['lr_rejected_fraction']:.3f} | "
                         f"{q.get('feature_matches') or ''} | {run['wall_s']} | |")
        else:
            lines.append(f"| {fb} | {rng} | {run['max_median_sigma_px']} | {run['exit']} | | | | | | | "
                         f"{run['wall_s']} | {run['message']} |")
    ok = [run for run in r["surface_runs"] if run["exit"] == 0]
    if ok:
        lines += [""] + [f"Timings ({run['name']}): {run['timings_s']}" for run in ok]
    fit = g["fit_frame"]
    lines += ["", f"'fit' rectified frame: {fit['size_px']} px; targets {g['targets_rectified_px']['labels']} at left "
              f"{fit['targets_px']['left']} and right {fit['targets_px']['right']} px; inside both frames: "
              f"{fit['targets_inside_both']}."]
    new = [run for run in ok if "checks" in run]
    if new:
        lines += ["", "## Checks of the convergent-pair runs (`--band features`)", "",
                  "| run | dense depth p5/p50/p95 m | at far / near limit | tie points near dense | dense - tie "
                  "median m | median abs m | points within 5 m of F2 / F11 / F12 / F13 | dz median m |",
                  "|---|---|---:|---:|---:|---:|---|---|"]
        for run in new:
            c = run["checks"]
            dd, tv = c["dense_rect_depth_m"], c["targets_vs_model"]
            lines.append(f"| {run['name']} | {dd['p5']} / {dd['p50']} / {dd['p95']} | "
                         f"{c['fraction_at_far_search_limit']} / {c['fraction_at_near_search_limit']} | "
                         f"{c['tie_points_with_dense_neighbours']} | {c['dense_minus_tie_depth_m'].get('p50', '')} | "
                         f"{c['dense_minus_tie_abs_median_m']} | "
                         + " / ".join(str(tv[k]["points_within_5m"]) for k in ("F2", "F11", "F12", "F13")) + " | "
                         + " / ".join(str(tv[k].get("dz_median_m", "-")) for k in ("F2", "F11", "F12", "F13"))
                         + " |")
    s = r["sanity"]
    if s:
        lines += ["", f"## Sanity checks ({s['run']})", "",
                  f"- dense point depth along the rectified axis {s['dense_rect_depth_m']} m; search limits "
                  f"{s['search_limits_rect_depth_m']} m; fraction within 2 % of the far limit "
                  f"{s['fraction_at_far_search_limit']}, of the near limit {s['fraction_at_near_search_limit']}.",
                  f"- dense minus tie-point depth where a dense point lies within 3 px of a tie point "
                  f"({s['tie_points_with_dense_neighbours']} tie points): {s['dense_minus_tie_depth_m']} m, "
                  f"median |diff| {s['dense_minus_tie_abs_median_m']} m.",
                  f"- targets vs the model (dense points within 5 m in map view): {s['targets_vs_model']}."]
    op = r.get("orient_pair")
    if op:
        a = op["all"]
        lines += ["", "## Both orientations adjusted together (`slopewatch pipeline orient-pair`)", "",
                  f"Affine-SIFT tie points between the original pictures: {a['tie_points']['matched']} matched, "
                  f"{a['tie_points']['used']} used ({op['ties_in_aoi']} in the area of interest, depth "
                  f"{op['tie_depth_in_aoi_m']} m); right-image residual median "
                  f"{a['tie_points']['residual_px']['median']:.2f} px, p95 {a['tie_points']['residual_px']['p95']:.2f} "
                  f"px. Median |row difference| of the ties in the rectified pair: {a['row_error_px']['before']:.2f} "
                  f"px with the two resections, {a['row_error_px']['after']:.2f} px adjusted. Baseline "
                  f"{a['baseline_m']:.3f} m; {op['seconds']} s.", "",
                  "| camera | moved m | turned deg | centre minus reference centre m |", "|---|---:|---:|---|"]
        for side, c in (("left", LEFT), ("right", RIGHT)):
            cr = a["cameras"][side]
            lines.append(f"| {c} | {cr['moved_m']:.3f} | {cr['rotated_deg']:.4f} | "
                         f"{np.round(np.array(cr['centre_m']) - REF_CENTRES[c], 3).tolist()} |")
        lines += ["", "Each target left out of the adjustment in turn and triangulated from the adjusted pair "
                  "(an independent check: 3 targets and the ties fix the datum):", "",
                  "| check target | range m | error x / y / z m | error 3D m |", "|---|---:|---|---:|"]
        for c in op["checks"]:
            e = c["error_m"]
            lines.append(f"| {c['label']} | {c['range_m']:.1f} | {e['x']:.3f} / {e['y']:.3f} / {e['z']:.3f} | "
                         f"{c['error_3d_m']:.3f} |")
        w, h = op["window_correlation"], op["held_out"]
        lines += ["", f"Window correlation at the {w['ties']} tie points in the area ({w['window_px']} x "
                  f"{w['window_px']} px windows in the adjusted rectified pair, best of 81 slants within +-0.8 px/px; "
                  f"the ties' local disparity slope x {w['tie_slope_x']} and y {w['tie_slope_y']} px/px):", "",
                  "| slants about | ZNCC at the tie | ZNCC at +-10 px | tie scores higher | tie above 0.8 |",
                  "|---|---|---|---:|---:|"]
        for name, label in (("local", "the neighbouring ties' plane"), ("fronto", "fronto-parallel")):
            c = w[name]
            lines.append(f"| {label} | {c['zncc_true']} | {c['zncc_wrong']} | {100 * c['true_beats_wrong']:.1f} % | "
                         f"{100 * c['true_above_0.8']:.1f} % |")
        lines += ["", f"Tie points left out of the band ({h['folds']} folds over {h['ties']} ties of the "
                  f"features band; 1 px = {h['depth_per_px_m']} m of depth at the ties; dense match with islands "
                  f"kept, {100 * h['measured_fraction']:.1f} % of the area measured):", "",
                  "| | ties | abs error px p50 / p75 / p90 |", "|---|---:|---|",
                  f"| band (interpolated ties) | {h['ties']} | " + " / ".join(str(v) for v in
                                                                     h['band_abs_error_px'].values()) + " |",
                  f"| dense match (median within 2 px) | {h['ties_with_dense_points']} | "
                  + " / ".join(str(v) for v in h['dense_abs_error_px'].values()) + " |",
                  f"| band at those ties | {h['ties_with_dense_points']} | "
                  + " / ".join(str(v) for v in h['band_abs_error_at_those_px'].values()) + " |"]
    lines += ["", "## Conclusion", "", *r.get("conclusion", ["(see the numbers above)"]), ""]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
