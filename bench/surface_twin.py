"""Benchmark: the epoch surface stage on the digital twin against its exact truth, beside plain SGBM.

For one twin folder (rendered here unless --twin names one) it runs, each in its own process (so that peak
memory is per variant):
  ours-c2f        surface_from_pair without a reference (coarse-to-fine band), epoch 0
  ours-sgbm-levels  ours-c2f with the band's pyramid levels as before: SGBM only, holes filled from the
                  farther side (SurfaceParams.coarse_refine False)
  ours-reference  surface_from_pair on epoch 0 guided by epoch 0's first surface as reference (the band a
                  reference gives; timed without the first pass)
  ours-median-cells  ours-c2f with each cell's height the median of its points (--cell-height median)
  ours-own-cells     ours-c2f with each cell's plane fitted to its own points only (--cell-neighbour-weight 0)
  ours-keep-islands  ours-c2f without the matcher's island filter (MatchParams.segment_min_px None)
  ours-lsm9          ours-c2f with a 9 px sub-pixel window (`pipeline surface --lsm-window-px 9`; default 7)
  ours-c2f-3it, ours-reference-3it  the same with the refinement before issue #29.1 (3 fixed iterations);
                  ours-reference also reports its surface minus the pyramid band's (same pair, per cell);
                  suffix -keep-restless: converged, keeping the pixels still moving at the last iteration;
                  suffix -lr1: the left-right check at 1 px (MatchParams.lr_tolerance_px before #29.8)
  plain-sgbm      plain full-range OpenCV SGBM (3-way, block 5, common settings) on the same rectified pair,
                  the site's whole depth range, no refinement, triangulated the same way, epoch 0
and compares every point with the twin's true epoch-0 surface: the depth error along the left camera's ray
(exact ray-surface intersection by Newton on the twin's height field). Coverage = measured points / pixels
of the area of interest 'slope' inside the rectified left image. Visible coverage (issue #5's target) =
measured points at pixels whose true ground both cameras see / those pixels: the pixels hidden from the
right camera (behind ridges, boulders) or outside its image, found by tracing the truth (twin_visibility.py,
outside the timed part), do not count. The surface model itself (the slope grid users open) is compared with
the truth at the cell centres (dem_errors). What the points' height error along Ze is made of (issue #29.8):
its RMS, NMAD and share of the squared error per class of points, by matching sigma over the pair's median,
by distance to the nearest unmatched pixel of interest, by incidence (height_error_breakdown).

--layout flank renders the twin's second layout (shared/twin/README.md "Layouts"); the default tag is then
x<scale>_flank. Writes bench/reports/surface_twin_<tag>.json and .md.
"""

from __future__ import annotations

import argparse
import gc
import json
import multiprocessing as mp
import os
import platform
import resource
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from server.epoch.files import read_image  # noqa: E402
from server.pipeline.dem_difference import nmad  # noqa: E402
from server.pipeline.match import plain_sgbm  # noqa: E402
from server.pipeline.rectify import rectify_pair, remap_image, valid_mask  # noqa: E402
from server.pipeline.stereo_surface import (  # noqa: E402
    ReferenceSurface,
    SurfaceParams,
    _aoi_mask,
    surface_from_pair,
)
from server.pipeline.triangulate import triangulate  # noqa: E402
from shared.config.loader import load_config  # noqa: E402
from shared.config.site import SiteConfig  # noqa: E402
from shared.geometry.camera import camera_from_site  # noqa: E402


def _load(twin: Path, epoch: int) -> tuple[Any, Any, Any, np.ndarray, np.ndarray, list[np.ndarray]]:
    site = load_config(twin / "site.toml", SiteConfig)
    left, right = camera_from_site(site.cameras["left"]), camera_from_site(site.cameras["right"])
    e = twin / "epochs" / f"{epoch:03d}"
    il, ir = read_image(e / "left.jpg", "left picture"), read_image(e / "right.jpg", "right picture")
    aoi = [np.array(p.vertices_px, float) for p in site.areas_of_interest if p.camera == "left" and p.name == "slope"]
    return site, left, right, il, ir, aoi


def depth_errors(twin: Path, centre: np.ndarray, xyz: np.ndarray) -> dict[str, np.ndarray]:
    """Per point against the epoch-0 truth surface: depth error along the ray, incidence, height error (m).

    The truth is the twin's reference height grid along Ze (truth/000.npz); rendered with truth_cell_m equal
    to the twin's 0.5 m height cells, its bilinear interpolation is exactly the rendered surface. 'depth_m' is
    the signed error along the ray from centre (exact ray-surface intersection by Newton); 'cos_incidence' the
    cosine between the ray and the true surface normal at the intersection (1 = face-on, 0 = grazing);
    'height_m' the error along Ze at the point's own (u, v). Points whose intersection fails are left out.
    """
    from scipy.interpolate import RegularGridInterpolator

    from shared.geometry.slope_frame import SlopeFrame
    from shared.twin.api import load_truth

    arrays, doc = load_truth(twin, 0)
    sf = doc["slope_frame"]
    frame = SlopeFrame(np.array(sf["origin_world_m"], float), np.array(sf["axes_rows_world"], float))
    height = RegularGridInterpolator((arrays["v_m"], arrays["u_m"]), arrays["reference_w_m"].astype(np.float64),
                                     bounds_error=False, fill_value=np.nan)
    c = frame.to_slope(centre)
    p = frame.to_slope(xyz)
    ray = p - c
    t_meas = np.linalg.norm(ray, axis=1)
    ray /= t_meas[:, None]

    def w_at(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The true height along Ze at slope coordinates (u, v); NaN outside the truth grid."""
        out: np.ndarray = height(np.column_stack([v, u]))
        return out

    def f(t: np.ndarray) -> np.ndarray:
        q = c + ray * t[:, None]
        out: np.ndarray = q[:, 2] - w_at(q[:, 0], q[:, 1])
        return out

    t = t_meas.copy()
    for _ in range(8):
        h = 0.02
        der = (f(t + h) - f(t - h)) / (2 * h)
        step = np.where(np.abs(der) > 1e-6, f(t) / der, 0.0)
        t = t - np.clip(np.nan_to_num(step), -5.0, 5.0)
    err = t_meas - t
    hit = c + ray * t[:, None]
    dh = 0.25  # half a truth cell: the gradient of the bilinear surface there
    hu, hv = hit[:, 0], hit[:, 1]
    gu = (w_at(hu + dh, hv) - w_at(hu - dh, hv)) / (2 * dh)
    gv = (w_at(hu, hv + dh) - w_at(hu, hv - dh)) / (2 * dh)
    normal = np.column_stack([-gu, -gv, np.ones_like(gu)])
    normal /= np.linalg.norm(normal, axis=1)[:, None]
    cos_inc = np.abs(np.einsum("ij,ij->i", normal, ray))
    dz = p[:, 2] - w_at(p[:, 0], p[:, 1])
    ok = np.isfinite(err) & np.isfinite(cos_inc) & np.isfinite(dz)
    return {"depth_m": err[ok], "cos_incidence": cos_inc[ok], "height_m": dz[ok], "index": np.flatnonzero(ok)}


def incidence_classes(e: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Depth error statistics of the points seen face-on (cos >= 0.7, >= 0.5) and at grazing incidence (< 0.2)."""
    out = {}
    for name, sel in (("cos_ge_0.7", e["cos_incidence"] >= 0.7), ("cos_ge_0.5", e["cos_incidence"] >= 0.5),
                      ("cos_lt_0.2", e["cos_incidence"] < 0.2)):
        if sel.any():
            out[name] = {"points_fraction": float(sel.mean()), **_stats(e["depth_m"][sel])}
    return out


def point_classes(rect: Any, cloud: Any, keep: np.ndarray) -> dict[str, np.ndarray]:
    """Per point: its matching sigma over the median, and its distance (px) to the nearest unmatched keep pixel.

    sigma_px is sigma_m back through triangulate's propagation (sigma_m = Z^2 / (f B) |ray| sigma_px).
    """
    rows, cols = cloud.pixel_rc[:, 0].astype(np.float64), cloud.pixel_rc[:, 1].astype(np.float64)
    z = (cloud.xyz_m - rect.left.pose.centre_m) @ rect.r_cw_rect[:, 2]
    xn, yn = (cols - rect.cx_left_px) / rect.focal_px, (rows - rect.cy_px) / rect.focal_px
    sigma_px = cloud.sigma_m / (z * z / (rect.focal_px * rect.baseline_m) * np.sqrt(xn * xn + yn * yn + 1.0))
    matched = ~keep  # pixels outside the keep mask are no holes
    matched[cloud.pixel_rc[:, 0], cloud.pixel_rc[:, 1]] = True
    dist = cv2.distanceTransform(matched.astype(np.uint8), cv2.DIST_L2, 3)
    return {"sigma_rel": sigma_px / float(np.median(sigma_px)),
            "hole_px": dist[cloud.pixel_rc[:, 0], cloud.pixel_rc[:, 1]]}


def height_error_breakdown(errs: dict[str, np.ndarray], classes: dict[str, np.ndarray]) -> dict[str, Any]:
    """What the points' height error along Ze is made of: by sigma, by distance to a hole, by incidence.

    Per class: share of the points, RMS, NMAD and share of the squared error (what the RMS is made of).
    """
    dz = errs["height_m"]
    total = float(np.sum(dz * dz))
    sig, hole = classes["sigma_rel"][errs["index"]], classes["hole_px"][errs["index"]]
    cos = errs["cos_incidence"]
    groups = {"sigma < 1 x median": sig < 1, "sigma 1-2 x median": (sig >= 1) & (sig < 2),
              "sigma 2-3 x median": (sig >= 2) & (sig < 3), "sigma >= 3 x median": sig >= 3,
              "next to a hole (1 px)": hole < 1.5, "2-3 px from a hole": (hole >= 1.5) & (hole < 3.5),
              "> 3 px from a hole": hole >= 3.5, "cos >= 0.7": cos >= 0.7, "cos 0.3-0.7": (cos >= 0.3) & (cos < 0.7),
              "cos < 0.3": cos < 0.3, "error beyond +-10 cm": np.abs(dz) > 0.1,
              "error beyond +-20 cm": np.abs(dz) > 0.2}
    if not np.ptp(sig) > 1e-3:  # one sigma for all (plain SGBM): no sigma classes
        groups = {k: v for k, v in groups.items() if not k.startswith("sigma")}
    out: dict[str, Any] = {}
    for name, sel in groups.items():
        e = dz[sel]
        if not e.size:
            continue
        out[name] = {"points_fraction": float(sel.mean()), "rms_m": float(np.sqrt(np.mean(e * e))),
                     "nmad_m": nmad(e), "mean_m": float(np.mean(e)),
                     "squared_error_share": float(np.sum(e * e) / max(total, 1e-30))}
    return out


def dem_errors(twin: Path, grid: Any) -> dict[str, Any]:
    """The slope grid's heights against the truth at the cell centres (along the twin's Ze), all and usable cells.

    Usable: at least a quarter of the median point count (the cells the change stage differences).
    """
    from scipy.interpolate import RegularGridInterpolator

    from shared.geometry.slope_frame import SlopeFrame
    from shared.twin.api import load_truth

    arrays, doc = load_truth(twin, 0, ("u_m", "v_m", "reference_w_m"))
    sf = doc["slope_frame"]
    truth_frame = SlopeFrame(np.array(sf["origin_world_m"], float), np.array(sf["axes_rows_world"], float))
    height = RegularGridInterpolator((arrays["v_m"], arrays["u_m"]), arrays["reference_w_m"].astype(np.float64),
                                     bounds_error=False, fill_value=np.nan)
    uu, vv = grid.spec.centres()
    ok = np.isfinite(grid.height_m)
    world = grid.frame.to_world(np.column_stack([uu[ok], vv[ok], grid.height_m[ok].astype(np.float64)]))
    q = truth_frame.to_slope(world)
    err = q[:, 2] - height(q[:, [1, 0]])
    count = grid.count[ok]
    usable = count >= 0.25 * float(np.median(count))
    fin = np.isfinite(err)

    def stats(e: np.ndarray) -> dict[str, float]:
        med = float(np.median(e))
        return {"cells": int(e.size), "rms_m": float(np.sqrt(np.mean(e ** 2))), "median_m": med,
                "nmad_m": nmad(e), "gt_10cm": float(np.mean(np.abs(e) > 0.1)),
                "gt_50cm": float(np.mean(np.abs(e) > 0.5))}

    return {"all": stats(err[fin]), "usable": stats(err[fin & usable])}


def _stats(err: np.ndarray) -> dict[str, float]:
    a = np.abs(err)
    med = float(np.median(err))
    return {"rms_m": float(np.sqrt(np.mean(err ** 2))), "median_m": med, "mean_m": float(np.mean(err)),
            "nmad_m": nmad(err), "p95_abs_m": float(np.percentile(a, 95)),
            "rms_inliers_m": float(np.sqrt(np.mean(err[a < 1.0] ** 2))),
            "gross_gt_1m_fraction": float(np.mean(a >= 1.0)), "gross_gt_50cm_fraction": float(np.mean(a >= 0.5))}


def _keep_mask(rect: Any, aoi: list[np.ndarray], grid_step_px: int = 1) -> np.ndarray:
    """The stage's keep mask: inside the rectified left image and the area of interest (on its grid)."""
    inside = valid_mask(rect, "left")
    mask = _aoi_mask(rect, aoi)
    keep = inside if mask is None else inside & mask
    if grid_step_px > 1:
        on_grid = np.zeros_like(keep)
        on_grid[::grid_step_px, ::grid_step_px] = True
        keep &= on_grid
    return keep


def _grid_area_coverage(ground_world_m: np.ndarray | None, grid: Any) -> dict[str, Any]:
    """Share of the visible ground's slope-grid cells that hold a height (the area a user sees covered).

    A cell is visible ground when the true surface point of at least one visible decision block (one ray per
    block of pixels, twin_visibility.py) falls in it; it is covered when the surface model has a height there.
    """
    if ground_world_m is None or grid is None or grid.frame is None:
        return {"visible_area_cells": 0, "visible_area_coverage": None}
    uvw = grid.frame.to_slope(ground_world_m)
    row, col = grid.spec.cell_index(uvw[:, 0], uvw[:, 1])
    ok = row >= 0
    cells = np.unique(row[ok] * grid.spec.cols + col[ok])
    if not cells.size:
        return {"visible_area_cells": 0, "visible_area_coverage": None}
    count = grid.count.ravel()
    covered = np.isfinite(grid.height_m.ravel()[cells])
    usable = count[cells] >= 0.25 * float(np.median(count[count > 0]))  # what the change stage differences
    return {"visible_area_cells": int(cells.size), "visible_area_coverage": float(covered.mean()),
            "visible_area_coverage_usable": float(usable.mean()), "visible_points_outside_grid": int((~ok).sum())}


def _visible_coverage(twin: Path, rect: Any, keep: np.ndarray, cloud: Any, overlap: int,
                      grid: Any = None) -> dict[str, Any]:
    """Coverage of the keep pixels whose true ground both cameras see (bench/twin_visibility.py)."""
    from twin_visibility import visibility  # bench/, the script's folder

    t0 = time.perf_counter()
    try:
        vis = visibility(twin, rect, keep)
    except Exception as exc:  # a failure here must not hang the parent waiting on the queue
        nan = float("nan")
        return {"visible_coverage": nan, "visible_pixels": 0, "occluded_fraction": nan, "sampled_fraction": nan,
                "visibility": {"error": repr(exc)}, "visibility_s": time.perf_counter() - t0}
    rc = cloud.pixel_rc
    at_visible = vis.visible[rc[:, 0], rc[:, 1]]
    n_vis = int(vis.stats["visible_pixels"])
    return {"visible_coverage": int(at_visible.sum()) / max(n_vis, 1), "visible_pixels": n_vis,
            **_grid_area_coverage(vis.ground_world_m, grid),
            "occluded_fraction": vis.stats["occluded_fraction"], "sampled_fraction": vis.stats["sampled_fraction"],
            "points_at_occluded_pixels": int((~at_visible).sum()),
            "visibility": {**vis.stats, "keep_matches_overlap": int(vis.stats["keep_pixels"]) == overlap},
            "visibility_s": time.perf_counter() - t0}


def _reset_peak_rss() -> None:
    """Reset this process's peak resident size (Linux: 5 > /proc/self/clear_refs resets VmHWM)."""
    Path("/proc/self/clear_refs").write_text("5")


def _peak_rss_mb() -> float:
    """Peak resident size since the start or the last reset (VmHWM), MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _band_agreement(diff_m: np.ndarray) -> dict[str, float]:
    """Reference-band minus pyramid-band surface of the same pair, per slope-grid cell (m)."""
    d = diff_m[np.isfinite(diff_m)]
    med = float(np.median(d))
    return {"cells": int(d.size), "mean_m": float(np.mean(d)), "median_m": med,
            "nmad_m": nmad(d), "p90_abs_m": float(np.quantile(np.abs(d), 0.9))}


def _variant(name: str, twin: str, q: Any) -> None:
    label = name
    twin_p = Path(twin)
    site, left, right, il, ir, aoi = _load(twin_p, 0)
    t0 = time.perf_counter()
    if name == "plain-sgbm":
        rect = rectify_pair(left, right)
        rl, rr = remap_image(il, rect.map_left), remap_image(ir, rect.map_right)
        near, far = site.depth_range_m
        d_hi = rect.disparity_for_depth(near * 0.95)
        d_lo = rect.disparity_for_depth(far * 1.05)
        t1 = time.perf_counter()
        disp = plain_sgbm(rl, rr, int(np.floor(d_lo)), int(np.ceil(d_hi)))
        t_match = time.perf_counter() - t1
        keep = _keep_mask(rect, aoi)
        sigma = np.full(disp.shape, 1.0 / 16.0 / np.sqrt(12.0), np.float32)
        cloud = triangulate(rect, disp, sigma, rl, mask=keep)
        seconds = time.perf_counter() - t0
        extra = {"match_s": t_match, "disparity_range_px": [d_lo, d_hi]}
        overlap = int(keep.sum())
        grid = None  # plain SGBM is not gridded here
    else:
        fixed3 = name.endswith("-3it")  # the refinement before issue #29.1: 3 iterations, no convergence test
        keep_restless = name.endswith("-keep-restless")  # converged, but pixels still moving are kept
        lr1 = name.endswith("-lr1")  # the left-right check before issue #29.8
        name = name.removesuffix("-3it").removesuffix("-keep-restless").removesuffix("-lr1")
        params = SurfaceParams(cell_height="median" if name == "ours-median-cells" else "plane")
        if fixed3:
            params = replace(params, match=replace(params.match, subpixel=replace(
                params.match.subpixel, max_iterations=3, step_tol_px=1e-12, restless_step_px=None)))
        if keep_restless:
            params = replace(params, match=replace(params.match, subpixel=replace(params.match.subpixel,
                                                                                  restless_step_px=None)))
        if lr1:
            params = replace(params, match=replace(params.match, lr_tolerance_px=1.0))
        if name == "ours-own-cells":
            params = replace(params, cell_neighbour_weight=0.0)
        if name == "ours-sgbm-levels":
            params = replace(params, coarse_refine=False)  # the band before: SGBM levels, background fill
        if name == "ours-keep-islands":
            params = replace(params, match=replace(params.match, segment_min_px=None))
        if name == "ours-lsm9":
            params = replace(params, match=replace(params.match, subpixel=replace(params.match.subpixel,
                                                                                  window_px=9)))
        res = surface_from_pair(il, ir, left, right, site.depth_range_m, params, aoi_polygons_px=aoi)
        if name == "ours-reference":
            # epoch 0 again, now guided by its own first surface (the band a reference gives)
            ref = ReferenceSurface(res.frame, res.slope_grid)
            first_h = res.slope_grid.height_m.copy()
            del res
            gc.collect()
            _reset_peak_rss()  # the peak of the guided pass alone, not of the first one
            t0 = time.perf_counter()
            res = surface_from_pair(il, ir, left, right, site.depth_range_m, params, reference=ref,
                                    aoi_polygons_px=aoi)
        seconds = time.perf_counter() - t0
        if name == "ours-reference":
            # issue #29.1: the same pair through the two bands must give the same surface
            extra_bands = _band_agreement(res.slope_grid.height_m - first_h)
        cloud = res.cloud
        rect = res.rect
        grid = res.slope_grid
        extra = {**res.timings_s, "qc": res.qc}
        if name == "ours-reference":
            extra["reference_minus_pyramid_band"] = extra_bands
        overlap = int(res.qc["overlap_pixels"])
        keep = _keep_mask(rect, aoi, params.grid_step_px)
    rss_mb = _peak_rss_mb()  # the stage's peak (before the checks)
    errs = depth_errors(twin_p, left.pose.centre_m, cloud.xyz_m)
    err = errs["depth_m"]
    dem = None if grid is None else dem_errors(twin_p, grid)
    vis = _visible_coverage(twin_p, rect, keep, cloud, overlap, grid)
    breakdown = height_error_breakdown(errs, point_classes(rect, cloud, keep))
    q.put({"variant": label, "seconds": seconds, "points": len(cloud), "coverage": len(cloud) / max(overlap, 1),
           **vis, "peak_rss_mb": rss_mb, "depth_error": _stats(err),
           "depth_error_by_incidence": incidence_classes(errs), "height_error_ze": _stats(errs["height_m"]),
           "height_error_breakdown": breakdown,
           "dem_error": dem,
           "median_sigma_m": float(np.median(cloud.sigma_m)), **{k: v for k, v in extra.items()}})


def run_variant(name: str, twin: Path) -> dict[str, Any]:
    """One variant in a fresh process."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_variant, args=(name, str(twin), q))
    p.start()
    out = q.get()
    p.join()
    return out  # type: ignore[no-any-return]


def main() -> int:
    """Render (or reuse) a twin, run each variant, write the report."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--twin", type=Path, default=None, help="an existing twin folder")
    ap.add_argument("--scale", type=float, default=0.25)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--layout", default="saxe", help="twin layout when rendering here: saxe (default) or flank")
    ap.add_argument("--runs", type=int, default=3, help="runs per variant (median reported)")
    ap.add_argument("--variants",
                    default="ours-c2f,ours-sgbm-levels,ours-reference,ours-median-cells,ours-own-cells,"
                            "ours-keep-islands,ours-lsm9,"
                            "plain-sgbm")
    ap.add_argument("--tag", default=None)
    args = ap.parse_args()
    twin = args.twin
    if twin is None:
        suffix = "" if args.layout == "saxe" else f"-{args.layout}"
        twin = Path(f"/tmp/slopewatch-bench-twin-s{args.seed}-x{args.scale}{suffix}")
        if not twin.exists():
            from shared.twin.api import render_scene
            from shared.twin.config import scenario_config

            cfg = scenario_config("stable", seed=args.seed, epochs=1, scale=args.scale, layout=args.layout)
            cfg.truth_cell_m = 0.5  # the twin's own height cells: bilinear truth is exact
            render_scene(cfg, twin)
    site = load_config(twin / "site.toml", SiteConfig)
    cam = site.cameras["left"]
    results: dict[str, Any] = {}
    for name in args.variants.split(","):
        runs = [run_variant(name, twin) for _ in range(args.runs)]
        best = runs[0]
        best["seconds_runs"] = [r["seconds"] for r in runs]
        best["seconds"] = statistics.median(best["seconds_runs"])
        best["peak_rss_mb"] = max(r["peak_rss_mb"] for r in runs)
        results[name] = best
        print(f"{name}: {best['seconds']:.2f} s, {best['points']} points, coverage {best['coverage']:.3f} "
              f"(visible {best['visible_coverage']:.3f}, occluded {100 * best['occluded_fraction']:.2f}%), "
              f"depth RMS {best['depth_error']['rms_m']:.3f} m (inliers {best['depth_error']['rms_inliers_m']:.3f}),"
              f" peak {best['peak_rss_mb']:.0f} MB", flush=True)
    layout = json.loads((twin / "twin.json").read_text()).get("layout", "saxe")
    tag = args.tag or (f"x{args.scale:g}" if layout == "saxe" else f"x{args.scale:g}_{layout}")
    report = {
        "benchmark": "surface_twin", "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "opencv": cv2.__version__, "numpy": np.__version__},
        "inputs": {"twin": str(twin), "scale": args.scale, "seed": args.seed, "layout": layout,
                   "image_px": [cam.width_px, cam.height_px],
                   "focal_px": cam.fx_px, "depth_range_m": list(site.depth_range_m), "runs": args.runs},
        "results": results,
    }
    out_json = ROOT / "bench" / "reports" / f"surface_twin_{tag}.json"
    out_json.write_text(json.dumps(report, indent=2, default=float) + "\n")
    lines = [f"# Epoch surface on the digital twin ({cam.width_px} x {cam.height_px} px, seed {args.seed}, layout "
             f"{layout})", "",
             f"{report['date_utc']}, {os.cpu_count()} CPUs, OpenCV {cv2.__version__}; median of {args.runs} runs; "
             "depth error along the left ray vs the twin's exact surface, area of interest 'slope'; visible cov.: "
             "points / pixels whose true ground both cameras see (occluded: the area of interest's other pixels); "
             "visible area: slope-grid cells holding visible ground that have a height (usable: at least a quarter "
             "of the median point count, the cells the change stage differences).",
             "",
             "| variant | time s | points | coverage | visible cov. | visible area (usable) | occluded | depth RMS m "
             "| RMS <1 m m | median m | NMAD m | >1 m | peak MB |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        e = r["depth_error"]
        area = ("n/a" if r.get("visible_area_coverage") is None else
                f"{r['visible_area_coverage']:.3f} ({r['visible_area_coverage_usable']:.3f})")
        lines.append(f"| {name} | {r['seconds']:.2f} | {r['points']} | {r['coverage']:.3f} | "
                     f"{r['visible_coverage']:.3f} | {area} | {100 * r['occluded_fraction']:.2f}% | {e['rms_m']:.3f} | "
                     f"{e['rms_inliers_m']:.3f} | {e['median_m']:+.3f} | {e['nmad_m']:.3f} | "
                     f"{100 * e['gross_gt_1m_fraction']:.2f}% | {r['peak_rss_mb']:.0f} |")
    lines += ["", "Surface model (slope grid) against the truth at the cell centres, along Ze (usable: cells with at "
              "least a quarter of the median point count):", "",
              "| variant | cells | RMS m | NMAD m | > 10 cm | > 0.5 m | usable cells | usable RMS m | usable NMAD m |",
              "|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        d = r.get("dem_error")
        if d:
            a, u = d["all"], d["usable"]
            lines.append(f"| {name} | {a['cells']} | {a['rms_m']:.3f} | {a['nmad_m']:.4f} | "
                         f"{100 * a['gt_10cm']:.2f}% | {100 * a['gt_50cm']:.2f}% | {u['cells']} | {u['rms_m']:.3f} | "
                         f"{u['nmad_m']:.4f} |")
    lines += ["", "Depth error by incidence (cosine between the ray and the true surface normal; grazing rays "
              "turn a disparity error into a long error along the ray) and the points' height error along Ze:", "",
              "| variant | cos >= 0.7: points, RMS m, NMAD m | cos >= 0.5: points, RMS m, NMAD m | "
              "cos < 0.2: points, RMS m | height along Ze: RMS m, NMAD m, > 0.5 m |",
              "|---|---|---|---|---|"]
    for name, r in results.items():
        b, z = r.get("depth_error_by_incidence", {}), r.get("height_error_ze")
        if not b or not z:
            continue
        cells = [f"{100 * b[k]['points_fraction']:.1f}%, {b[k]['rms_m']:.3f}, {b[k]['nmad_m']:.3f}" if k in b
                 else "n/a" for k in ("cos_ge_0.7", "cos_ge_0.5")]
        g = b.get("cos_lt_0.2")
        graze = f"{100 * g['points_fraction']:.1f}%, {g['rms_m']:.3f}" if g else "n/a"
        lines.append(f"| {name} | {cells[0]} | {cells[1]} | {graze} | {z['rms_m']:.3f}, {z['nmad_m']:.3f}, "
                     f"{100 * z['gross_gt_50cm_fraction']:.3f}% |")
    lines += ["", "What the points' height error along Ze is made of (issue #29.8): per class of points, its share of "
              "the points, RMS, NMAD, mean and share of the squared error (sigma: the point's matching sigma over "
              "the pair's median; hole: distance to the nearest unmatched pixel of interest; cos: incidence):", "",
              "| variant | class | points | RMS m | NMAD m | mean m | share of squared error |",
              "|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        for cls, c in (r.get("height_error_breakdown") or {}).items():
            lines.append(f"| {name} | {cls} | {100 * c['points_fraction']:.2f}% | {c['rms_m']:.3f} | "
                         f"{c['nmad_m']:.3f} | {c['mean_m']:+.4f} | {100 * c['squared_error_share']:.1f}% |")
    lines += ["", "Sub-pixel refinement (issue #29.1): iterations (largest over the chunks), final step (the 90th "
              "percentile of a chunk's steps, largest chunk), and for the reference band its surface minus the "
              "pyramid band's on the same pair, per slope-grid cell:", "",
              "| variant | median sigma px | LSM iterations | final step px | ref - pyramid: mean m | median m "
              "| NMAD m | abs p90 m |", "|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        qc = r.get("qc")
        if not qc:
            continue
        band = r.get("reference_minus_pyramid_band")
        diffs = ("n/a",) * 4 if not band else (f"{band['mean_m']:+.4f}", f"{band['median_m']:+.4f}",
                                               f"{band['nmad_m']:.4f}", f"{band['p90_abs_m']:.4f}")
        lines.append(f"| {name} | {qc['median_sigma_px']:.3f} | {qc.get('lsm_iterations', 3)} | "
                     f"{qc.get('lsm_final_step_px', float('nan')):.4f} | {' | '.join(diffs)} |")
    out_json.with_name(f"surface_twin_{tag}.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out_json} and .md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
