"""`slopewatch pipeline disparity`: dense left-image disparity of an already rectified pair, as PFM."""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from server.pipeline.match import MatchParams, match_pair
from server.pipeline.pfm import read_pfm, write_pfm
from shared.clitools import print_json
from shared.errors import SlopewatchError
from shared.fsutil import atomic_write_text

NAME = "disparity"
HELP = "dense disparity of a rectified pair (Middlebury PFM: right x = left x - d, invalid = +inf)"
SIDECAR_FORMAT = "slopewatch-disparity"
SIDECAR_FORMAT_VERSION = 1
# widest search range accepted (SGBM's cost volume grows with it: 4096 px at 21 MP would need ~170 GB)
MAX_RANGE_PX = 4096.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of the disparity command."""
    parser.add_argument("left", type=Path, help="left rectified image (PNG, PPM, JPEG, TIFF)")
    parser.add_argument("right", type=Path, help="right rectified image, same size")
    parser.add_argument("--range", nargs=2, type=float, required=True, metavar=("MIN", "MAX"),
                        help="disparity search range in pixels (|MIN|, |MAX| below the image width; at most "
                        "4096 px wide)")
    parser.add_argument("--out", type=Path, required=True, help="output disparity, PFM")
    parser.add_argument("--fill", action="store_true",
                        help="infill holes (occlusions, rejected pixels) by background propagation")
    parser.add_argument("--no-refine", action="store_true", help="skip the least-squares sub-pixel refinement")
    parser.add_argument("--predicted", type=Path, default=None,
                        help="predicted disparity (PFM, +inf unknown): search only predicted +- margin")
    parser.add_argument("--margin", type=float, default=8.0, help="band half-width around --predicted, px")
    parser.add_argument("--sigma-out", type=Path, default=None, help="also write the matching precision (PFM)")
    parser.add_argument("--confidence-out", type=Path, default=None,
                        help="also write the per-pixel confidence 0..1 (PFM; 0 = not measured)")
    parser.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


def _read_image(path: Path) -> np.ndarray:
    if not path.is_file():
        raise SlopewatchError(f"image {path} does not exist")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SlopewatchError(f"image {path} cannot be decoded (not an image OpenCV reads)")
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    return np.ascontiguousarray(img)


def _sidecar(args: argparse.Namespace, params: MatchParams, qc: dict[str, Any], shape: tuple[int, int],
             seconds: float) -> dict[str, Any]:
    return {
        "format": SIDECAR_FORMAT, "format_version": SIDECAR_FORMAT_VERSION,
        "convention": "left-image disparity; right x = left x - d; +inf = invalid",
        "left": str(args.left), "right": str(args.right), "out": str(args.out),
        "width_px": shape[1], "height_px": shape[0],
        "range_px": list(args.range), "predicted": None if args.predicted is None else str(args.predicted),
        "margin_px": args.margin if args.predicted is not None else None,
        "params": asdict(params), "qc": qc, "seconds": round(seconds, 3),
    }


def run(args: argparse.Namespace) -> int:
    """Match the pair, write the PFM (and its JSON sidecar), print what was done."""
    d_min, d_max = args.range
    if not (math.isfinite(d_min) and math.isfinite(d_max) and d_max > d_min):
        raise SlopewatchError(f"--range {d_min} {d_max}: expected finite MIN < MAX")
    if d_max - d_min > MAX_RANGE_PX:
        raise SlopewatchError(f"--range {d_min} {d_max}: {d_max - d_min:g} px wide, at most {MAX_RANGE_PX:g} px")
    if not args.out.parent.is_dir():
        raise SlopewatchError(f"--out {args.out}: folder {args.out.parent} does not exist")
    left, right = _read_image(args.left), _read_image(args.right)
    if left.shape[:2] != right.shape[:2]:
        raise SlopewatchError(f"left {args.left} is {left.shape[1]}x{left.shape[0]} px but right {args.right} "
                              f"is {right.shape[1]}x{right.shape[0]} px: a rectified pair has one size")
    if max(abs(d_min), abs(d_max)) >= left.shape[1]:
        raise SlopewatchError(f"--range {d_min} {d_max}: a disparity must be smaller than the image width "
                              f"({left.shape[1]} px)")
    if left.ndim != right.ndim:
        left = left if left.ndim == 2 else cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
        right = right if right.ndim == 2 else cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
    predicted = None
    if args.predicted is not None:
        predicted = read_pfm(args.predicted)
        if predicted.shape != left.shape[:2]:
            raise SlopewatchError(f"--predicted {args.predicted} is {predicted.shape[1]}x{predicted.shape[0]} "
                                  f"px, the images are {left.shape[1]}x{left.shape[0]} px")
        predicted = np.where(np.isfinite(predicted), predicted, np.nan).astype(np.float32)
    params = replace(MatchParams(), fill_holes=args.fill, refine=not args.no_refine)
    start = time.perf_counter()
    result = match_pair(left, right, d_min, d_max, params, predicted_px=predicted, margin_px=args.margin)
    seconds = time.perf_counter() - start
    disparity = np.where(np.isfinite(result.disparity_px), result.disparity_px, np.inf).astype(np.float32)
    qc = result.qc.as_dict()
    summary = _sidecar(args, params, qc, left.shape[:2], seconds)
    write_pfm(args.out, disparity)
    if args.sigma_out is not None:
        write_pfm(args.sigma_out, np.where(np.isfinite(result.sigma_px), result.sigma_px, np.inf))
    if args.confidence_out is not None:
        write_pfm(args.confidence_out, result.confidence)
    atomic_write_text(args.out.with_name(args.out.name + ".json"), json.dumps(summary, indent=2) + "\n")
    if args.json:
        print_json(summary)
    else:
        valid = float(np.isfinite(result.disparity_px).mean())
        print(f"wrote {args.out}: {left.shape[1]}x{left.shape[0]} px, {100 * valid:.1f}% valid "
              f"({100 * qc['measured_fraction']:.1f}% measured), {seconds:.2f} s")
    return 0
