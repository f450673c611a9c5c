"""Benchmark: a close-range pair with its baseline along the image's vertical axis, ours beside plain SGBM.

Input: the Middlebury 2014 Motorcycle pair at quarter size (../shared/data/middlebury2014-motorcycle-q, see its
SOURCE.txt: f 994.978 px, principal point (311.193, 254.877) px, doffs 31.086 px, baseline 193.001 mm, ground
truth +inf = unknown). Its calibration is scaled by --scale-geometry (default 0.2, baseline 38.6 mm): the same
pictures a 1:5 copy of the scene would give, the object 0.42-1.0 m away (median 0.55 m). Two layouts:
  horizontal  the pair as published (baseline along the image rows)
  vertical    both pictures turned 90 deg clockwise, their calibration (principal points) and attitude turned
              with them: the baseline runs along the image's columns, the right camera below the left one
Variants per layout, each through our own cameras and rectification (rectify_pair):
  ours        surface_from_pair with the defaults over --depth-range-m (78 px of disparity: searched whole at
              full resolution; the code before #29.8's full-range search went through a level at quarter size)
  plain-sgbm  plain full-range OpenCV SGBM (3-way, block 5, disp12MaxDiff 1) on the same rectified pair,
              over the same depth range, triangulated the same way (its points pass SGBM's own left-right check)
Every point is projected into the published left picture and its disparity (f B / Z - doffs) compared with
the ground truth there. Area = the pixels with ground truth; coverage = area pixels holding a point;
consistent = within 1 px of the truth. 'on plain's consistent pixels': the share of the pixels where plain
SGBM (same layout) is consistent that ours covers, and covers consistently.
--before-tree DIR runs the same variants with another checkout's code (e.g. a worktree of the commit
before) in the same run. Writes bench/reports/surface_close_range.json and .md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, os.environ.get("SLOPEWATCH_TREE", str(ROOT)))

from middlebury import MOTORCYCLE, load_motorcycle  # noqa: E402

from server.pipeline.dem_difference import nmad  # noqa: E402
from server.pipeline.match import plain_sgbm  # noqa: E402
from server.pipeline.rectify import rectify_pair, remap_image, valid_mask  # noqa: E402
from server.pipeline.stereo_surface import surface_from_pair  # noqa: E402
from server.pipeline.triangulate import triangulate  # noqa: E402
from shared.geometry.camera import Camera, CameraModel, Pose  # noqa: E402

F_PX, CX_PX, CY_PX, DOFFS_PX, BASELINE_M = 994.978, 311.193, 254.877, 31.086, 0.193001
TURN = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # camera axes of a picture turned clockwise


def cameras(layout: str, size: tuple[int, int], scale: float) -> tuple[Camera, Camera]:
    """The pair's cameras (world = the published left camera's frame, metres) for a layout."""
    h, w = size
    b = BASELINE_M * scale
    if layout == "horizontal":
        return (Camera(CameraModel(w, h, F_PX, F_PX, CX_PX, CY_PX), Pose(np.zeros(3), np.eye(3))),
                Camera(CameraModel(w, h, F_PX, F_PX, CX_PX + DOFFS_PX, CY_PX), Pose(np.array([b, 0, 0]), np.eye(3))))
    if layout == "vertical":
        # a pixel (u, v) of the published picture is (h - 1 - v, u) in the turned one
        return (Camera(CameraModel(h, w, F_PX, F_PX, h - 1 - CY_PX, CX_PX), Pose(np.zeros(3), TURN)),
                Camera(CameraModel(h, w, F_PX, F_PX, h - 1 - CY_PX, CX_PX + DOFFS_PX),
                       Pose(np.array([b, 0, 0]), TURN)))
    raise ValueError(f"layout '{layout}': expected 'horizontal' or 'vertical'")


def pictures(layout: str, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pictures as the layout's cameras took them."""
    if layout == "vertical":
        return (np.ascontiguousarray(cv2.rotate(left, cv2.ROTATE_90_CLOCKWISE)),
                np.ascontiguousarray(cv2.rotate(right, cv2.ROTATE_90_CLOCKWISE)))
    return left, right


def score(xyz_m: np.ndarray, gt: np.ndarray, scale: float) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
    """Points against the ground truth in the published left picture: stats, covered and consistent masks."""
    h, w = gt.shape
    z = xyz_m[:, 2]
    u = np.rint(F_PX * xyz_m[:, 0] / z + CX_PX).astype(np.int64)
    v = np.rint(F_PX * xyz_m[:, 1] / z + CY_PX).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (z > 0)
    u, v, d = u[inside], v[inside], F_PX * BASELINE_M * scale / z[inside] - DOFFS_PX
    truth = gt[v, u]
    known = np.isfinite(truth)
    err = d[known] - truth[known]
    area = np.isfinite(gt)
    covered = np.zeros(gt.shape, bool)
    covered[v[known], u[known]] = True
    good = np.zeros(gt.shape, bool)
    ok = np.abs(err) <= 1.0
    good[v[known][ok], u[known][ok]] = True
    n_area = int(area.sum())
    stats = {"points": len(xyz_m), "points_on_truth": int(known.sum()),
             "coverage": float(covered.sum() / n_area), "consistent_coverage": float(good.sum() / n_area),
             "bad1_of_points": float(np.mean(~ok)) if err.size else float("nan"),
             "median_abs_error_px": float(np.median(np.abs(err))) if err.size else float("nan"),
             "depth_error_nmad_mm": float("nan")}
    if err.size:
        dz = z[inside][known] * err / (d[known] + DOFFS_PX)  # dZ = Z dd / (d + doffs)
        stats["depth_error_nmad_mm"] = 1e3 * nmad(dz)
    return stats, covered, good


def run_variant(variant: str, layout: str, scale: float, depth_range_m: tuple[float, float]) -> dict[str, Any]:
    """One variant on one layout: its points scored against the truth (or the refusal it gave)."""
    il, ir, gt = load_motorcycle()
    left, right = cameras(layout, gt.shape, scale)
    pl, pr = pictures(layout, il, ir)
    t0 = time.perf_counter()
    try:
        if variant == "ours":
            res = surface_from_pair(pl, pr, left, right, depth_range_m)
            xyz, extra = res.cloud.xyz_m, {"rectified_px": [res.rect.width_px, res.rect.height_px],
                                           "median_sigma_px": res.qc["median_sigma_px"]}
        elif variant == "plain-sgbm":
            rect = rectify_pair(left, right)
            rl, rr = remap_image(pl, rect.map_left), remap_image(pr, rect.map_right)
            near, far = depth_range_m
            d_lo, d_hi = rect.disparity_for_depth(far), rect.disparity_for_depth(near)
            disp = plain_sgbm(rl, rr, int(np.floor(d_lo)), int(np.ceil(d_hi)))
            sigma = np.full(disp.shape, 1.0 / 16.0 / np.sqrt(12.0), np.float32)
            xyz = triangulate(rect, disp, sigma, rl, mask=valid_mask(rect, "left")).xyz_m
            extra = {"rectified_px": [rect.width_px, rect.height_px], "disparity_range_px": [d_lo, d_hi]}
        else:
            raise ValueError(f"variant '{variant}': expected 'ours' or 'plain-sgbm'")
    except Exception as exc:  # a refusal is a result here: it is what the code does with this pair
        return {"seconds": time.perf_counter() - t0, "refused": f"{type(exc).__name__}: {exc}"}
    seconds = time.perf_counter() - t0
    stats, covered, good = score(xyz, gt, scale)
    return {"seconds": seconds, **stats, **extra,
            "covered_rows_cols": np.argwhere(covered).tolist(), "good_rows_cols": np.argwhere(good).tolist()}


def _in_subprocess(variant: str, layout: str, args: argparse.Namespace, tree: Path) -> dict[str, Any]:
    """run_variant with another checkout's code first on the path."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--one", f"{variant}:{layout}",
           "--scale-geometry", str(args.scale_geometry), "--depth-range-m", *(str(v) for v in args.depth_range_m)]
    out = subprocess.run(cmd, env={**os.environ, "SLOPEWATCH_TREE": str(tree)}, capture_output=True, text=True,
                         check=True)
    result: dict[str, Any] = json.loads(out.stdout)
    return result


def _overlap(ours: dict[str, Any], plain: dict[str, Any]) -> dict[str, float] | None:
    """Share of plain SGBM's consistent pixels that ours covers, and covers consistently."""
    if "refused" in ours or "refused" in plain or not plain["good_rows_cols"]:
        return None
    s = {tuple(p) for p in plain["good_rows_cols"]}
    cov = {tuple(p) for p in ours["covered_rows_cols"]}
    good = {tuple(p) for p in ours["good_rows_cols"]}
    return {"pixels": len(s), "covered": len(s & cov) / len(s), "consistent": len(s & good) / len(s)}


def main() -> int:
    """Run both layouts, both variants (and the before tree's), write the report."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale-geometry", type=float, default=0.2, help="factor on the published baseline")
    ap.add_argument("--depth-range-m", type=float, nargs=2, default=(0.35, 1.2), metavar=("NEAR", "FAR"))
    ap.add_argument("--runs", type=int, default=3, help="runs per variant (median time reported)")
    ap.add_argument("--before-tree", type=Path, default=None, help="a checkout whose code runs beside this one")
    ap.add_argument("--before-label", default=None, help="what the before tree is (default: its path)")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)  # VARIANT:LAYOUT, JSON on stdout
    args = ap.parse_args()
    depth_range = (float(args.depth_range_m[0]), float(args.depth_range_m[1]))
    if args.one:
        variant, layout = args.one.split(":")
        print(json.dumps(run_variant(variant, layout, args.scale_geometry, depth_range), default=float))
        return 0
    trees: list[tuple[str, Path | None]] = [("", None)]
    if args.before_tree is not None:
        trees.append(("before ", args.before_tree.resolve()))
    results: dict[str, dict[str, Any]] = {}
    for label, tree in trees:
        for layout in ("horizontal", "vertical"):
            for variant in ("ours", "plain-sgbm"):
                runs = [run_variant(variant, layout, args.scale_geometry, depth_range) if tree is None
                        else _in_subprocess(variant, layout, args, tree) for _ in range(args.runs)]
                r = runs[0]
                r["seconds_runs"] = [x["seconds"] for x in runs]
                r["seconds"] = statistics.median(r["seconds_runs"])
                name = f"{label}{variant} {layout}"
                results[name] = r
                print(name, {k: v for k, v in r.items() if not k.endswith("rows_cols")}, flush=True)
        for layout in ("horizontal", "vertical"):
            ov = _overlap(results[f"{label}ours {layout}"], results[f"{label}plain-sgbm {layout}"])
            results[f"{label}ours {layout}"]["on_plain_consistent"] = ov
    _, _, gt = load_motorcycle()
    z_true = F_PX * BASELINE_M * args.scale_geometry / (gt[np.isfinite(gt)] + DOFFS_PX)
    z_lo, z_med, z_hi = (float(v) for v in np.percentile(z_true, [0, 50, 100]))
    report = {
        "benchmark": "surface_close_range", "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "opencv": cv2.__version__, "numpy": np.__version__},
        "inputs": {"pair": str(MOTORCYCLE), "image_px": [gt.shape[1], gt.shape[0]],
                   "truth_pixels": int(np.isfinite(gt).sum()),
                   "scale_geometry": args.scale_geometry, "baseline_m": BASELINE_M * args.scale_geometry,
                   "depth_range_m": list(depth_range), "object_depth_m": [z_lo, z_med, z_hi], "runs": args.runs,
                   "before_tree": None if args.before_tree is None else str(args.before_label or args.before_tree)},
        "results": {k: {kk: vv for kk, vv in v.items() if not kk.endswith("rows_cols")} for k, v in results.items()},
    }
    out = ROOT / "bench" / "reports" / "surface_close_range.json"
    out.write_text(json.dumps(report, indent=2, default=float) + "\n")
    lines = [f"# Close-range pair, baseline along the rows or the columns (Middlebury 2014 Motorcycle, "
             f"{gt.shape[1]} x {gt.shape[0]} px)", "",
             f"{report['date_utc']}, {os.cpu_count()} CPUs, OpenCV {cv2.__version__}; median time of {args.runs} "
             f"runs; calibration scaled by {args.scale_geometry:g} (baseline "
             f"{1e3 * BASELINE_M * args.scale_geometry:.1f} mm, object {z_lo:.2f}-{z_hi:.2f} m away, median "
             f"{z_med:.2f} m), "
             f"depth range {depth_range[0]:g}-{depth_range[1]:g} m; "
             f"area: the {int(np.isfinite(gt).sum())} pixels with ground truth; consistent: within 1 px of it"
             + ("" if args.before_tree is None else f"; 'before': the code of {args.before_label or args.before_tree}")
             + ".", "",
             "| variant | layout | time s | points | coverage | consistent coverage | bad-1 of its points | "
             "median abs error px | depth NMAD mm | on plain's consistent pixels: covered, consistent | "
             "rectified px |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        variant, layout = name.rsplit(" ", 1)
        if "refused" in r:
            lines.append(f"| {variant} | {layout} | {r['seconds']:.2f} | refused: {r['refused']} "
                         "| | | | | | | |")
            continue
        ov = r.get("on_plain_consistent")
        ov_s = "" if not ov else f"{100 * ov['covered']:.1f}%, {100 * ov['consistent']:.1f}%"
        lines.append(f"| {variant} | {layout} | {r['seconds']:.2f} | {r['points']} | {100 * r['coverage']:.1f}% | "
                     f"{100 * r['consistent_coverage']:.1f}% | {100 * r['bad1_of_points']:.1f}% | "
                     f"{r['median_abs_error_px']:.3f} | {r['depth_error_nmad_mm']:.2f} | {ov_s} | "
                     f"{r['rectified_px'][0]} x {r['rectified_px'][1]} |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out} and .md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
