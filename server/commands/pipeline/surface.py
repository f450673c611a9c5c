"""`slopewatch pipeline surface`: one epoch's surface model and point cloud from a stereo pair."""

from __future__ import annotations

import argparse
from pathlib import Path

from server.commands.pipeline._exits import EXIT_OK, call_service
from server.epoch.surface import SurfaceOptions, build_surface
from server.epoch.surface_folder import DEFAULT_CLOUD_FORMATS
from server.pipeline.match import MatchParams
from server.pipeline.subpixel import SubpixelParams
from server.pipeline.surface import NEIGHBOUR_WEIGHT
from shared.clitools import print_json
from shared.config.loader import load_config
from shared.config.site import SiteConfig

NAME = "surface"
HELP = "surface model, point cloud and mesh of one epoch from a stereo pair (products + report.json in --out)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of the surface command."""
    parser.add_argument("--site", type=Path, required=True, help="site.toml with both cameras' orientation")
    parser.add_argument("--left", type=Path, required=True, help="left picture (original, distorted)")
    parser.add_argument("--right", type=Path, required=True, help="right picture")
    parser.add_argument("--left-camera", default="left", help="key of the left camera in site.toml")
    parser.add_argument("--right-camera", default="right", help="key of the right camera in site.toml")
    parser.add_argument("--reference", type=Path, default=None,
                        help="an earlier surface folder: its slope frame, grid and the search band")
    parser.add_argument("--out", type=Path, required=True,
                        help="output folder (must not exist or be empty: refused before computing)")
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
    parser.add_argument("--formats", type=formats_arg, default=DEFAULT_CLOUD_FORMATS, metavar="LIST",
                        help="point cloud files, comma-separated from ply, las, txt (default ply,las; the "
                             "text cloud is opt-in: 6 M lines at 21 MP)")
    parser.add_argument("--json", action="store_true", help="print report.json on stdout")


def formats_arg(text: str) -> tuple[str, ...]:
    """The --formats list: comma-separated point cloud formats (checked by SurfaceOptions, naming the option)."""
    return tuple(f.strip().lower() for f in text.split(",") if f.strip())


def options_from(args: argparse.Namespace) -> SurfaceOptions:
    """The surface options of the command line (checked by the service, naming the option)."""
    return SurfaceOptions(left_camera=args.left_camera, right_camera=args.right_camera, cell_m=args.cell_m,
                          cell_height=args.cell_height, cell_neighbour_weight=args.cell_neighbour_weight,
                          grid_step_px=args.grid_step_px, max_median_sigma_px=args.max_median_sigma_px,
                          rectify_frame=args.rectify_frame, band=args.band, lsm_window_px=args.lsm_window_px,
                          lsm_prefilter_px=args.lsm_prefilter_px, island_min_px=args.island_min_px,
                          cloud_formats=args.formats)


def run(args: argparse.Namespace) -> int:
    """build_surface on the files named; exit 3 when the data refuses the epoch (fog, no texture)."""
    site = load_config(args.site, SiteConfig)
    result = call_service(NAME, lambda: build_surface(site, args.left, args.right, args.out, options_from(args),
                                                      reference_surface=args.reference))
    if isinstance(result, int):
        return result
    if args.json:
        print_json(result.report)
    else:
        print(f"wrote {args.out}: {result.points} points, "
              f"{100 * float(result.qc['measured_fraction_of_overlap']):.1f}% of the overlap measured, "
              f"cell {float(result.qc['cell_m']):.3f} m, {result.timings_s['total_s']:.1f} s")
    return EXIT_OK
