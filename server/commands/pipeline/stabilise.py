"""`slopewatch pipeline stabilise`: box rotation between an image and its reference (seed 002 sect. 3.1)."""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from server.commands.pipeline._exits import EXIT_OK, rejected
from server.epoch.files import (
    camera_model_of,
    check_same_camera,
    load_site_camera,
    read_image,
    stable_mask_from_site,
    write_image,
)
from server.pipeline.stabilise import MODELS, StabiliseInputError, apply, focal_camera, stabilise
from shared.clitools import print_json
from shared.errors import SlopewatchError
from shared.geometry.rotation import opk_deg_to_r_cw, r_cw_to_opk_deg

NAME = "stabilise"
HELP = "rotation of one image against its reference image (3-DoF rotation, 8-DoF homography or 4-DoF)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Command-line options."""
    parser.add_argument("--reference", required=True, help="reference image (the attitude to restore)")
    parser.add_argument("--image", required=True, help="image to correct")
    parser.add_argument("--site", help="site.toml holding the camera calibration")
    parser.add_argument("--camera", help="camera key in site.toml [cameras]")
    parser.add_argument("--focal-px", type=float, help="principal distance in pixels when there is no site.toml")
    parser.add_argument("--mask", help="stable-area mask (PNG, non-zero = stable), reference pixel grid; "
                        "default: the site's stable_areas polygons of the camera, else the whole frame")
    parser.add_argument("--model", choices=MODELS, default="rotation", help="motion model (default rotation)")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the robust estimator")
    parser.add_argument("--output", help="write the image resampled to the reference attitude (undistorted)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    """Estimate, print the result; write the corrected image only when asked and accepted; exit 3 when rejected."""
    if (args.site is None) == (args.focal_px is None):
        raise SlopewatchError("give either --site with --camera, or --focal-px")
    if args.site is not None and args.camera is None:
        raise SlopewatchError("--site needs --camera NAME")
    if args.focal_px is not None and not (math.isfinite(args.focal_px) and args.focal_px > 0):
        raise SlopewatchError(f"--focal-px {args.focal_px}: expected a positive number of pixels")
    ref = read_image(args.reference, "reference image")
    img = read_image(args.image, "image")
    check_same_camera(args.reference, args.image)
    site_r_cw = None
    mask = None
    if args.site is not None:
        site, section = load_site_camera(args.site, args.camera)
        camera = camera_model_of(section)
        mask = stable_mask_from_site(site, args.camera)
        if section.orientation is not None:
            ori = section.orientation
            site_r_cw = opk_deg_to_r_cw(ori.omega_deg, ori.phi_deg, ori.kappa_deg)
    else:
        camera = focal_camera(ref.shape[1], ref.shape[0], float(args.focal_px))
    if args.mask is not None:
        mask = read_image(args.mask, "mask", gray=True)
    if mask is not None and mask.shape[:2] == ref.shape[:2] and not mask.any():
        raise SlopewatchError(f"stable-area mask {args.mask or 'of the site'} has no stable (non-zero) pixel")
    t0 = time.perf_counter()
    try:
        result = stabilise(ref, img, camera, mask, args.model, args.seed)
    except StabiliseInputError as exc:
        raise SlopewatchError(str(exc)) from None
    elapsed = time.perf_counter() - t0
    out = result.to_dict()
    out["reference"] = str(args.reference)
    out["image"] = str(args.image)
    out["elapsed_s"] = round(elapsed, 3)
    if site_r_cw is not None and result.verdict == "ok":
        # the image camera's attitude: R_cw(image) = R_cw(reference) R
        att = r_cw_to_opk_deg(site_r_cw @ result.rotation)
        out["camera_attitude_deg"] = {"omega": att[0], "phi": att[1], "kappa": att[2]}
    if args.output is not None and result.verdict == "ok":
        write_image(args.output, apply(img, camera, result))
        out["output"] = str(args.output)
    if args.json:
        print_json(_finite(out))
    else:
        so, sp, sk = (f"{v:.5f}" for v in result.rotation_deg)
        print(f"{result.verdict}{': ' + result.reason if result.reason else ''}")
        print(f"model {result.model}: omega {so} phi {sp} kappa {sk} deg; "
              f"{result.inliers} inliers of {result.matches} matches, residual {result.residual_px:.3f} px RMS, "
              f"coverage {result.coverage:.0%}")
    if result.verdict != "ok":
        return rejected(NAME, "not_stabilised", result.reason or result.verdict)
    return EXIT_OK


def _finite(obj: object) -> object:
    """Replace NaN/inf by None so the JSON is strict."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, float | np.floating) and not math.isfinite(float(obj)):
        return None
    if isinstance(obj, np.floating):
        return float(obj)
    return obj
