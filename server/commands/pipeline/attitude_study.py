"""`slopewatch pipeline attitude-study`: seed 002 Table 1, attitude errors through forward intersection."""

from __future__ import annotations

import argparse
import math

import numpy as np

from server.epoch.files import load_site_camera
from server.pipeline.attitude import (
    AXES,
    SEED_002_SIGMA_DEG,
    SEED_002_TABLE_1,
    compare_with_seed,
    geometry_from_cameras,
    monte_carlo,
    saxe_geometry,
    table_statistics,
)
from shared.clitools import print_json
from shared.errors import SlopewatchError
from shared.geometry.rotation import opk_deg_to_r_cw

NAME = "attitude-study"
HELP = "Monte Carlo of camera attitude errors through forward intersection (seed 002 Table 1)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Command-line options."""
    parser.add_argument("--sigma-deg", type=float, nargs=3, metavar=("OMEGA", "PHI", "KAPPA"),
                        default=SEED_002_SIGMA_DEG, help="attitude error sigmas, degrees (default: seed 002)")
    parser.add_argument("--draws", type=int, default=1000, help="Monte Carlo draws (default 1000)")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--distances-m", type=float, nargs="+", default=[480.0, 552.0, 604.0, 643.0, 695.0],
                        help="point distances from the baseline midpoint, metres")
    parser.add_argument("--perturb", choices=("both", "same", "left", "right"), default="left",
                        help="which cameras get errors: independent per camera, one shared triplet, or one "
                        "camera only (default left: the reading that reproduces Table 1)")
    parser.add_argument("--axes", choices=("camera", "world-opk"), default="world-opk",
                        help="errors about image axes, or added to world omega-phi-kappa (default)")
    parser.add_argument("--baseline-m", type=float, default=150.0, help="assumed geometry: box separation")
    parser.add_argument("--right-height-m", type=float, default=-10.0, help="assumed: right box height offset")
    parser.add_argument("--azimuth-deg", type=float, default=60.0, help="assumed: mean viewing azimuth")
    parser.add_argument("--elevation-deg", type=float, nargs="+", default=[10.0, 11.0, 12.0, 13.0, 14.0],
                        help="assumed: elevation angle of each point seen from the boxes")
    parser.add_argument("--site", help="take the two camera orientations from site.toml instead")
    parser.add_argument("--cameras", nargs=2, metavar=("LEFT", "RIGHT"), help="camera keys in site.toml")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    """Run the study and print Table 1's statistics beside the seed's."""
    if args.draws < 10 or args.draws > 1_000_000:
        raise SlopewatchError(f"--draws {args.draws}: expected 10 .. 1000000")
    if any(not math.isfinite(s) or s < 0 for s in args.sigma_deg):
        raise SlopewatchError(f"--sigma-deg {args.sigma_deg}: expected non-negative degrees")
    if any(d <= 0 for d in args.distances_m):
        raise SlopewatchError("--distances-m: expected positive distances")
    dist = tuple(args.distances_m)
    if args.site is not None:
        if not args.cameras:
            raise SlopewatchError("--site needs --cameras LEFT RIGHT")
        centres, rots = [], []
        for name in args.cameras:
            _, sec = load_site_camera(args.site, name)
            if sec.orientation is None:
                raise SlopewatchError(f"{args.site}: camera '{name}' has no [orientation]")
            o = sec.orientation
            centres.append([o.x_m, o.y_m, o.z_m])
            rots.append(opk_deg_to_r_cw(o.omega_deg, o.phi_deg, o.kappa_deg))
        geometry = geometry_from_cameras(np.array(centres), np.array(rots), dist)
        source = f"site {args.site} cameras {args.cameras[0]}, {args.cameras[1]}"
    else:
        if len(args.elevation_deg) != len(dist):
            raise SlopewatchError(f"--elevation-deg needs one value per distance ({len(dist)})")
        geometry = saxe_geometry(dist, args.baseline_m, args.right_height_m, args.azimuth_deg,
                                 tuple(args.elevation_deg), (0.0,) * len(dist))
        source = "seed 002 geometry (assumptions: see server/pipeline/attitude.py saxe_geometry)"
    errors = monte_carlo(geometry, tuple(args.sigma_deg), args.draws, args.seed, args.perturb, args.axes)
    stats = table_statistics(errors, geometry.distances_m)
    comparison = compare_with_seed(stats)
    out = {
        "geometry": source, "sigma_deg": list(args.sigma_deg), "draws": args.draws, "seed": args.seed,
        "perturb": args.perturb, "axes": args.axes,
        "centres_m": geometry.centres.tolist(), "points_m": geometry.points.tolist(),
        "statistics": {a: {str(d): dict(zip(("rms_m", "max_m", "min_m", "pct_below_10cm"), v, strict=True))
                           for d, v in rows.items()} for a, rows in stats.items()},
        "seed_002_table_1": {a: {str(d): list(v) for d, v in rows.items()} for a, rows in SEED_002_TABLE_1.items()},
        "comparison": comparison,
    }
    if args.json:
        print_json(out)
        return 0
    print(f"{source}; sigma {args.sigma_deg} deg; {args.draws} draws; perturb {args.perturb}, axes {args.axes}")
    for axis in AXES:
        print(f"{axis.upper():8s} distance   RMS    max    min  %<10cm   | seed 002: RMS max min %")
        for d, (rms, mx, mn, pct) in stats[axis].items():
            paper = SEED_002_TABLE_1.get(axis, {}).get(d)
            ptxt = " ".join(f"{v:g}" for v in paper) if paper else "-"
            print(f"         {d:5d} m {rms:6.3f} {mx:6.3f} {mn:6.3f} {pct:6.1f}   | {ptxt}")
    if comparison.get("cells"):
        print(f"closeness to Table 1: RMS differences {comparison['rms_diff_rms_m']:.3f} m RMS, "
              f"max {comparison['rms_diff_max_abs_m']:.3f} m; % column max {comparison['pct_diff_max_abs']:.1f}")
    return 0
