"""`slopewatch pipeline resect`: a camera's exterior orientation from ground control points."""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from server.commands.pipeline._calibration_io import read_points_csv, write_orientations
from server.epoch.files import camera_model_of, load_site_camera
from server.pipeline.eccentricity import prism_position
from server.pipeline.resection import Resection, resect
from shared.clitools import print_json
from shared.config.site import CameraSection
from shared.errors import SlopewatchError
from shared.geometry.camera import CameraModel

NAME = "resect"
HELP = "space resection from GCPs (world CSV label,X,Y,Z + image CSV label,x,y); optionally into site.toml"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Command-line options."""
    parser.add_argument("--site", required=True, help="site.toml with the camera's calibration")
    parser.add_argument("--camera", required=True, help="camera key in site.toml")
    parser.add_argument("--gcps", required=True, help="CSV label,X,Y,Z (world metres)")
    parser.add_argument("--image-points", required=True, help="CSV label,x,y (pixels of the original image)")
    parser.add_argument("--scale", type=float, default=1.0,
                        help="multiply image coordinates by this (when measured on a resized image)")
    parser.add_argument("--threshold-px", type=float, default=4.0, help="RANSAC inlier threshold, pixels")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--write", action="store_true", help="write the orientation into site.toml")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def matched_points(gcps: dict[str, np.ndarray], image: dict[str, np.ndarray]) -> tuple[list[str], np.ndarray,
                                                                                       np.ndarray]:
    """Labels present in both files, their world and image coordinates."""
    labels = sorted(set(gcps) & set(image))
    if len(labels) < 4:
        raise SlopewatchError(f"only {len(labels)} labels are in both the GCP and the image-point files "
                              f"({', '.join(labels) or 'none'}): at least 4 are needed")
    return labels, np.array([gcps[k] for k in labels]), np.array([image[k] for k in labels])


def resection_report(res: Resection, labels: list[str], model: CameraModel, section: CameraSection,
                     ) -> dict[str, Any]:
    """JSON-ready description of a resection."""
    o, p, k = res.pose.opk_deg
    out: dict[str, Any] = {
        "centre_m": [float(v) for v in res.pose.centre_m],
        "attitude_deg": {"omega": o, "phi": p, "kappa": k},
        "rms_px": res.rms_px,
        "inliers": int(res.inliers.sum()),
        "points": [{"label": lab, "du_px": float(r[0]), "dv_px": float(r[1]),
                    "residual_px": float(np.hypot(r[0], r[1])), "inlier": bool(i)}
                   for lab, r, i in zip(labels, res.residuals_px, res.inliers, strict=True)],
    }
    if section.prism_eccentricity_m is not None:
        out["prism_m"] = prism_position(res.pose, np.array(section.prism_eccentricity_m)).tolist()
    return out


def run(args: argparse.Namespace) -> int:
    """Resect, print per-point residuals; write the orientation only on success and when asked."""
    _, section = load_site_camera(args.site, args.camera)
    model = camera_model_of(section)
    if not args.scale > 0:
        raise SlopewatchError(f"--scale {args.scale}: expected a positive factor")
    labels, xyz, uv = matched_points(read_points_csv(args.gcps, ("X", "Y", "Z")),
                                     read_points_csv(args.image_points, ("x", "y")))
    uv = uv * args.scale
    outside = [lab for lab, q in zip(labels, uv, strict=True)
               if not (0 <= q[0] <= model.width_px and 0 <= q[1] <= model.height_px)]
    if outside:
        raise SlopewatchError(f"image points {outside} lie outside the {model.width_px}x{model.height_px} px "
                              "image of the calibration (wrong --scale?)")
    try:
        res = resect(xyz, uv, model, args.seed, args.threshold_px)
    except ValueError as exc:
        raise SlopewatchError(str(exc)) from None
    out = resection_report(res, labels, model, section)
    if args.write:
        out["written"] = write_orientations(args.site, {args.camera: res.pose})
    if args.json:
        print_json(out)
    else:
        print(f"centre {np.round(res.pose.centre_m, 3).tolist()} m; omega-phi-kappa "
              f"{[round(v, 5) for v in res.pose.opk_deg]} deg; RMS {res.rms_px:.2f} px")
        for pt in out["points"]:
            print(f"  {pt['label']:>10s} {pt['du_px']:8.2f} {pt['dv_px']:8.2f}  {'' if pt['inlier'] else 'OUTLIER'}")
    return 0
