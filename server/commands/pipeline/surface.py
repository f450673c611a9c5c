"""`slopewatch pipeline surface`: one epoch's surface model and point cloud from a stereo pair."""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from server.epoch.surface_folder import discard, publish, read_reference, staging_dir, write_epoch
from server.pipeline.match import MatchParams
from server.pipeline.rectify import RectifyError
from server.pipeline.stereo_surface import SurfaceInputError, SurfaceParams, surface_from_pair
from server.pipeline.subpixel import SubpixelParams
from server.pipeline.surface import NEIGHBOUR_WEIGHT
from shared import __version__
from shared.clitools import print_json
from shared.config.loader import load_config
from shared.config.site import SiteConfig
from shared.errors import SlopewatchError
from shared.fsutil import atomic_write_text, sha256_file
from shared.geometry.camera import camera_from_site

NAME = "surface"
HELP = "surface model, point cloud and mesh of one epoch from a stereo pair (products + report.json in --out)"
REPORT_FORMAT_VERSION = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of the surface command."""
    parser.add_argument("--site", type=Path, required=True, help="site.toml with both cameras' orientation")
    parser.add_argument("--left", type=Path, required=True, help="left picture (original, distorted)")
    parser.add_argument("--right", type=Path, required=True, help="right picture")
    parser.add_argument("--left-camera", default="left", help="key of the left camera in site.toml")
    parser.add_argument("--right-camera", default="right", help="key of the right camera in site.toml")
    parser.add_argument("--reference", type=Path, default=None,
                        help="an earlier surface folder: its slope frame, grid and the search band")
    parser.add_argument("--out", type=Path, required=True, help="output folder (must not exist or be empty)")
    parser.add_argument("--cell-m", type=float, default=None,
                        help="grid cell, metres (default 4 ground pixels, or twice a coarser point spacing)")
    parser.add_argument("--cell-height", choices=("plane", "median"), default="plane",
                        help="cell height: a robust plane's value at the cell centre (default; steadier where "
                             "points fall unevenly) or the median of the cell's points")
    parser.add_argument("--cell-neighbour-weight", type=float, default=NEIGHBOUR_WEIGHT,
                        help="weight of the 8 neighbouring cells' points in a cell's plane (edge; corners the "
                             "square), 0 = the cell's own points only (default 0.15: a steadier height, fine "
                             "relief a little smoother)")
    parser.add_argument("--grid-step-px", type=int, default=1,
                        help="a point at every N-th pixel of the rectified left image (default 1; seed 002: 2)")
    parser.add_argument("--max-median-sigma-px", type=float, default=0.2,
                        help="refuse the epoch when the median matching precision is worse (fog, snow), px")
    parser.add_argument("--rectify-frame", choices=("centre", "fit"), default="centre",
                        help="rectified canvas: the left image's size about the image centres (default), or "
                             "'fit': both images' whole footprints (strongly convergent pairs)")
    parser.add_argument("--band", choices=("pyramid", "features"), default="pyramid",
                        help="search band without --reference: a coarse-to-fine pyramid (default), or "
                             "'features': interpolated affine-SIFT tie points (strongly convergent pairs)")
    parser.add_argument("--lsm-window-px", type=int, default=SubpixelParams().window_px,
                        help="least-squares sub-pixel window, odd, px (default 7; larger: smaller noise, fine "
                             "relief and small changes smoothed away)")
    parser.add_argument("--lsm-prefilter-px", type=float, default=SubpixelParams().prefilter_sigma_px,
                        help="Gaussian sigma that smooths both pictures for the sub-pixel iterations against "
                             "interpolation bias, px (default 0.5; 0 = off)")
    parser.add_argument("--island-min-px", type=int, default=MatchParams().segment_min_px,
                        help="drop regions of the refined disparity smaller than this, cut off from the surface "
                             "around them by steps > 1 px or holes (islands of wrong matches), px; 0 keeps "
                             "them (default 200)")
    parser.add_argument("--json", action="store_true", help="print report.json on stdout")


def _read_image(path: Path, what: str) -> np.ndarray:
    if not path.is_file():
        raise SlopewatchError(f"--{what} {path}: file does not exist")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise SlopewatchError(f"--{what} {path}: not an image OpenCV can decode")
    return np.asarray(img, np.uint8)


def _camera(site: SiteConfig, key: str, option: str) -> Any:
    if key not in site.cameras:
        raise SlopewatchError(f"--{option} '{key}': site '{site.site_id}' has cameras {sorted(site.cameras)}")
    try:
        return camera_from_site(site.cameras[key])
    except ValueError as exc:
        raise SlopewatchError(f"--{option} '{key}': {exc}") from None


def run(args: argparse.Namespace) -> int:
    """Run every stage for one epoch and publish the products folder."""
    t_start = time.perf_counter()
    site = load_config(args.site, SiteConfig)
    left_cam = _camera(site, args.left_camera, "left-camera")
    right_cam = _camera(site, args.right_camera, "right-camera")
    if args.cell_m is not None and not args.cell_m > 0:
        raise SlopewatchError(f"--cell-m {args.cell_m}: expected a positive cell size in metres")
    left_img, right_img = _read_image(args.left, "left"), _read_image(args.right, "right")
    reference = read_reference(args.reference, site.site_id) if args.reference is not None else None
    aoi = [np.array(p.vertices_px, float) for p in site.areas_of_interest if p.camera == args.left_camera]
    if not 1 <= args.grid_step_px <= 64:
        raise SlopewatchError(f"--grid-step-px {args.grid_step_px}: expected 1..64")
    if not args.max_median_sigma_px > 0:
        raise SlopewatchError(f"--max-median-sigma-px {args.max_median_sigma_px}: expected a positive value")
    if not (3 <= args.lsm_window_px <= 31 and args.lsm_window_px % 2 == 1):
        raise SlopewatchError(f"--lsm-window-px {args.lsm_window_px}: expected an odd number of pixels, 3..31")
    if not 0 <= args.lsm_prefilter_px <= 3:
        raise SlopewatchError(f"--lsm-prefilter-px {args.lsm_prefilter_px}: expected 0 (off) .. 3 px")
    if not 0 <= args.cell_neighbour_weight <= 1:
        raise SlopewatchError(f"--cell-neighbour-weight {args.cell_neighbour_weight}: expected 0 (own points "
                              "only) .. 1")
    if not 0 <= args.island_min_px <= 1_000_000:
        raise SlopewatchError(f"--island-min-px {args.island_min_px}: expected 0 (keep islands) .. 1000000 px")
    base = SurfaceParams()
    subpixel = replace(base.match.subpixel, window_px=args.lsm_window_px, prefilter_sigma_px=args.lsm_prefilter_px)
    match = replace(base.match, subpixel=subpixel,
                    segment_min_px=args.island_min_px or None)
    params = replace(base, cell_m=args.cell_m, grid_step_px=args.grid_step_px,
                     max_median_sigma_px=args.max_median_sigma_px, rectify_frame=args.rectify_frame,
                     band=args.band, cell_height=args.cell_height,
                     cell_neighbour_weight=args.cell_neighbour_weight, match=match)
    t_load = time.perf_counter() - t_start
    try:
        result = surface_from_pair(left_img, right_img, left_cam, right_cam, site.depth_range_m, params,
                                   reference=reference, aoi_polygons_px=aoi)
    except (SurfaceInputError, RectifyError) as exc:
        raise SlopewatchError(f"no surface for {args.left.name} + {args.right.name}: {exc}") from None
    stage = staging_dir(args.out)
    try:
        t0 = time.perf_counter()
        timings = {"load_s": t_load, **result.timings_s}
        report: dict[str, Any] = {
            "format": "slopewatch-surface-report", "format_version": REPORT_FORMAT_VERSION,
            "site_id": site.site_id, "crs_epsg": site.crs_epsg,
            "inputs": {"left": str(args.left), "right": str(args.right),
                       "left_sha256": sha256_file(args.left), "right_sha256": sha256_file(args.right),
                       "reference": None if args.reference is None else str(args.reference),
                       "image_px": [int(left_img.shape[1]), int(left_img.shape[0])]},
            "points": len(result.cloud),
            "coverage": {"measured_fraction_of_overlap": result.qc["measured_fraction_of_overlap"],
                         "slope_grid_cells_filled": result.slope_grid.coverage},
            "qc": result.qc,
            "versions": {"slopewatch": __version__, "opencv": cv2.__version__, "numpy": np.__version__,
                         "python": platform.python_version()},
            "timings_s": timings,
        }
        write_epoch(stage, result, site.site_id, site.crs_epsg, report)
        timings["write_s"] = time.perf_counter() - t0
        timings["total_s"] = time.perf_counter() - t_start
        report["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
        # rewrite the report with the write timing (the folder is still private)
        on_disk = json.loads((stage / "report.json").read_text())
        on_disk["timings_s"] = report["timings_s"]
        atomic_write_text(stage / "report.json", json.dumps(on_disk, indent=2, allow_nan=False) + "\n")
        publish(stage, args.out)
    except BaseException:
        discard(stage)
        raise
    if args.json:
        print_json(on_disk)
    else:
        print(f"wrote {args.out}: {len(result.cloud)} points, "
              f"{100 * float(result.qc['measured_fraction_of_overlap']):.1f}% of the overlap measured, "
              f"cell {float(result.qc['cell_m']):.3f} m, {timings['total_s']:.1f} s")
    return 0
