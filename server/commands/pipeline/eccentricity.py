"""`slopewatch pipeline eccentricity`: prism eccentricity from calibration poses (seed 002 eq. 1)."""

from __future__ import annotations

import argparse
import math
from typing import Any

import numpy as np

from server.commands.pipeline._calibration_io import read_points_csv, update_site_camera
from server.commands.pipeline.resect import matched_points
from server.epoch.files import camera_model_of, load_site_camera
from server.pipeline.eccentricity import estimate_eccentricity
from server.pipeline.resection import resect
from shared.clitools import print_json
from shared.errors import SlopewatchError

NAME = "eccentricity"
HELP = "prism eccentricity from several poses: resection per pose + total-station prism position (eq. 1)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Command-line options."""
    parser.add_argument("--site", required=True, help="site.toml with the camera's calibration")
    parser.add_argument("--camera", required=True, help="camera key in site.toml")
    parser.add_argument("--gcps", required=True, help="CSV label,X,Y,Z of the test-field targets")
    parser.add_argument("--pose", nargs=4, action="append", required=True,
                        metavar=("IMAGE_POINTS_CSV", "PRISM_X", "PRISM_Y", "PRISM_Z"),
                        help="one calibration pose: its image points and the measured prism (repeat)")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--write", action="store_true", help="write prism_eccentricity_m into site.toml")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    """Resect each pose, estimate e, print per-pose residuals; write only on success and when asked."""
    _, section = load_site_camera(args.site, args.camera)
    model = camera_model_of(section)
    gcps = read_points_csv(args.gcps, ("X", "Y", "Z"))
    poses, prisms, rms = [], [], []
    for csv_path, *xyz_text in args.pose:
        try:
            prism = np.array([float(v) for v in xyz_text])
        except ValueError:
            raise SlopewatchError(f"--pose {csv_path}: prism coordinates {xyz_text} are not numbers") from None
        if not np.all(np.isfinite(prism)):
            raise SlopewatchError(f"--pose {csv_path}: prism coordinates must be finite")
        labels, xyz, uv = matched_points(gcps, read_points_csv(csv_path, ("x", "y")))
        try:
            res = resect(xyz, uv, model, args.seed, labels=labels)
        except ValueError as exc:
            raise SlopewatchError(f"{csv_path}: {exc}") from None
        poses.append(res.pose)
        prisms.append(prism)
        rms.append(res.rms_px)
    est = estimate_eccentricity(poses, prisms)
    out: dict[str, Any] = {
        "eccentricity_m": est.eccentricity_m.tolist(),
        "sd_m": [None if not math.isfinite(v) else float(v) for v in est.sd_m],
        "sd_of_mean_m": [None if not math.isfinite(v) else float(v) for v in est.sd_mean_m],
        "frame": "OpenCV camera frame (x right, y down, z forward)",
        "poses": [{"image_points": p[0], "resection_rms_px": r, "residual_m": e.tolist()}
                  for p, r, e in zip(args.pose, rms, est.residuals_m, strict=True)],
    }
    if args.write:
        update_site_camera(args.site, args.camera,
                           {"prism_eccentricity_m": [float(v) for v in est.eccentricity_m]})
        out["written"] = str(args.site)
    if args.json:
        print_json(out)
    else:
        e = est.eccentricity_m
        print(f"eccentricity {e[0]:.4f} {e[1]:.4f} {e[2]:.4f} m (camera frame) from {est.poses} poses; "
              f"sd {np.round(est.sd_m, 4).tolist()} m")
    return 0
