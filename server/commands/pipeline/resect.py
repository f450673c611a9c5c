"""`slopewatch pipeline resect`: a camera's exterior orientation from ground control points."""

from __future__ import annotations

import argparse
import math
from typing import Any

import numpy as np

from server.commands.pipeline._calibration_io import read_points_csv, write_orientations
from server.epoch.files import camera_model_of, load_site_camera
from server.pipeline.eccentricity import prism_position
from server.pipeline.resection import PARAMETERS, Resection, resect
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
    parser.add_argument("--threshold-px", type=float, default=4.0,
                        help="inlier threshold on a point's reprojection residual, pixels")
    parser.add_argument("--fix-centre", type=float, nargs=3, metavar=("X", "Y", "Z"), default=None,
                        help="surveyed projection centre (world metres): only the attitude is solved, or with "
                             "--centre-sigma-m the centre is weighted by that sigma")
    parser.add_argument("--centre-sigma-m", type=float, default=None,
                        help="standard deviation of the --fix-centre coordinates, metres (default: held fixed)")
    parser.add_argument("--sigma-px", type=float, default=1.0,
                        help="a-priori image measurement sigma, pixels (weights the centre against the points)")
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


def _num(v: float) -> float | None:
    """A float for JSON; None where it is not finite (JSON has no NaN)."""
    return float(v) if math.isfinite(v) else None


def resection_report(res: Resection, labels: list[str], model: CameraModel, section: CameraSection,
                     ) -> dict[str, Any]:
    """JSON-ready description of a resection (every number finite or null)."""
    o, p, k = res.pose.opk_deg
    out: dict[str, Any] = {
        "centre_m": [float(v) for v in res.pose.centre_m],
        "attitude_deg": {"omega": o, "phi": p, "kappa": k},
        "rms_px": _num(res.rms_px),
        "rms_inliers_px": _num(res.rms_px),
        "rms_all_px": _num(res.rms_all_px),
        "inliers": int(res.inliers.sum()),
        "threshold_px": res.threshold_px,
        "method": res.method,
        "centre_mode": res.centre_mode,
        "sigma0_px": _num(res.sigma0_px),
        "redundancy": res.redundancy,
        "sigma": {name: _num(v) for name, v in res.sigmas.items()},
        "covariance": {"parameters": list(PARAMETERS),
                       "matrix": [[_num(v) for v in row] for row in res.covariance]},
        "points": [{"label": lab, "du_px": _num(r[0]), "dv_px": _num(r[1]),
                    "residual_px": _num(float(np.hypot(r[0], r[1]))), "inlier": bool(i)}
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
    if args.centre_sigma_m is not None and args.fix_centre is None:
        raise SlopewatchError("--centre-sigma-m needs --fix-centre X Y Z (the surveyed centre it is the sigma of)")
    labels, xyz, uv = matched_points(read_points_csv(args.gcps, ("X", "Y", "Z")),
                                     read_points_csv(args.image_points, ("x", "y")))
    uv = uv * args.scale
    outside = [lab for lab, q in zip(labels, uv, strict=True)
               if not (0 <= q[0] <= model.width_px and 0 <= q[1] <= model.height_px)]
    if outside:
        raise SlopewatchError(f"image points {outside} lie outside the {model.width_px}x{model.height_px} px "
                              "image of the calibration (wrong --scale?)")
    centre = None if args.fix_centre is None else np.array(args.fix_centre, float)
    try:
        res = resect(xyz, uv, model, args.seed, args.threshold_px, fix_centre_m=centre,
                     centre_sigma_m=args.centre_sigma_m, sigma_px=args.sigma_px, labels=labels)
    except ValueError as exc:
        raise SlopewatchError(str(exc)) from None
    out = resection_report(res, labels, model, section)
    if args.write:
        out["written"] = write_orientations(args.site, {args.camera: res.pose})
    if args.json:
        print_json(out)
    else:
        sd = res.sigmas
        print(f"centre {np.round(res.pose.centre_m, 3).tolist()} m ({res.centre_mode}); omega-phi-kappa "
              f"{[round(v, 5) for v in res.pose.opk_deg]} deg; RMS {res.rms_all_px:.2f} px over all "
              f"{len(labels)} points, {res.rms_px:.2f} px over {int(res.inliers.sum())} inliers "
              f"(--threshold-px {res.threshold_px:g}, {res.method})")
        print(f"  sigma omega/phi/kappa {sd['omega_deg']:.4f} / {sd['phi_deg']:.4f} / {sd['kappa_deg']:.4f} deg; "
              f"centre {sd['x_m']:.3f} / {sd['y_m']:.3f} / {sd['z_m']:.3f} m (sigma0 {res.sigma0_px:.2f} px, "
              f"redundancy {res.redundancy})")
        for pt in out["points"]:
            du, dv = pt["du_px"], pt["dv_px"]
            shown = "behind the camera" if du is None or dv is None else f"{du:8.2f} {dv:8.2f}"
            print(f"  {pt['label']:>10s} {shown}  {'' if pt['inlier'] else 'OUTLIER'}")
    return 0
