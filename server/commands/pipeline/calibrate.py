"""`slopewatch pipeline calibrate`: camera intrinsics (and a stereo pair) from chessboard or ChArUco images."""

from __future__ import annotations

import argparse
import re
from collections.abc import Callable
from typing import Any

import numpy as np

from server.commands.pipeline._calibration_io import update_site_camera
from server.epoch.files import read_image
from server.pipeline.calibration import (
    CalibrationOptions,
    IntrinsicCalibration,
    board_object_points,
    calibrate_intrinsics,
    charuco_board,
    find_board_corners,
    find_charuco_corners,
    stereo_calibrate,
)
from shared.clitools import print_json
from shared.errors import SlopewatchError
from shared.geometry.camera import CameraModel

NAME = "calibrate"
HELP = "intrinsics from chessboard or ChArUco images (stereo when --right-images is given); optionally into site.toml"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Command-line options."""
    parser.add_argument("--images", nargs="+", required=True, help="chessboard images of the (left) camera")
    parser.add_argument("--right-images", nargs="+", help="simultaneous images of the right camera (stereo)")
    parser.add_argument("--board", default="9x6", help="inner corners COLSxROWS (default 9x6)")
    parser.add_argument("--square-m", type=float, required=True, help="chessboard square size, metres")
    parser.add_argument("--charuco-marker-m", type=float,
                        help="a ChArUco board with this marker side, metres (--board then counts squares)")
    parser.add_argument("--dictionary", default="DICT_5X5_100", help="ArUco dictionary of the ChArUco board")
    parser.add_argument("--free-aspect", action="store_true", help="estimate fx and fy separately")
    parser.add_argument("--zero-tangential", action="store_true", help="hold p1 = p2 = 0")
    parser.add_argument("--fix-k3", action="store_true", help="hold k3 = 0")
    parser.add_argument("--site", help="site.toml to write the calibration into (with --camera)")
    parser.add_argument("--camera", help="camera key in site.toml for the (left) images")
    parser.add_argument("--right-camera", help="camera key in site.toml for the right images")
    parser.add_argument("--station-id", help="station id when the camera section does not exist yet")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _board(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m or int(m.group(1)) < 2 or int(m.group(2)) < 2:
        raise SlopewatchError(f"--board '{text}': expected inner corners as COLSxROWS, e.g. 9x6")
    return int(m.group(1)), int(m.group(2))


View = tuple[Any, Any, Any]  # board points (N, 3), image points (N, 2), corner ids (N,)


def _common(a: View, b: View) -> View | None:
    """The corners both cameras saw: (board points, left points, right points), None when under 6."""
    ia, ib = {int(i): k for k, i in enumerate(a[2])}, {int(i): k for k, i in enumerate(b[2])}
    both = sorted(set(ia) & set(ib))
    if len(both) < 6:
        return None
    ka, kb = [ia[i] for i in both], [ib[i] for i in both]
    return a[0][ka], a[1][ka], b[1][kb]


def _corners(paths: list[str], detect: Callable[[Any], View | None]) -> tuple[list[Any], tuple[int, int], list[str]]:
    found: list[Any] = []
    skipped = []
    size: tuple[int, int] | None = None
    for path in paths:
        gray = read_image(path, "calibration image", gray=True)
        s = (gray.shape[1], gray.shape[0])
        if size is None:
            size = s
        elif s != size:
            raise SlopewatchError(f"{path}: {s[0]}x{s[1]} px but the first image is {size[0]}x{size[1]} px")
        c = detect(gray)
        found.append(c)
        if c is None:
            skipped.append(path)
    assert size is not None
    return found, size, skipped


def _model_dict(m: CameraModel) -> dict[str, Any]:
    return {"width_px": m.width_px, "height_px": m.height_px, "fx_px": m.fx_px, "fy_px": m.fy_px,
            "cx_px": m.cx_px, "cy_px": m.cy_px, "k1": m.k1, "k2": m.k2, "k3": m.k3, "p1": m.p1, "p2": m.p2}


def _report(c: IntrinsicCalibration, skipped: list[str]) -> dict[str, Any]:
    return {"camera": _model_dict(c.model), "rms_px": c.rms_px, "views": c.views,
            "per_view_rms_px": list(c.per_view_rms_px), "skipped_images": skipped}


def run(args: argparse.Namespace) -> int:
    """Detect corners, calibrate, print; write into site.toml only when everything succeeded."""
    cols, rows = _board(args.board)
    if not args.square_m > 0:
        raise SlopewatchError(f"--square-m {args.square_m}: expected a positive size in metres")
    if args.site and not args.camera:
        raise SlopewatchError("--site needs --camera NAME")
    if args.right_camera and not args.right_images:
        raise SlopewatchError("--right-camera needs --right-images")
    opts = CalibrationOptions(fix_aspect_ratio=not args.free_aspect, zero_tangential=args.zero_tangential,
                              fix_k3=args.fix_k3)
    if args.charuco_marker_m is not None:
        try:
            board = charuco_board((cols, rows), args.square_m, args.charuco_marker_m, args.dictionary)
        except ValueError as exc:
            raise SlopewatchError(f"ChArUco board: {exc}") from None

        def detect(gray: Any) -> View | None:
            return find_charuco_corners(gray, board)
    else:
        obj, ids = board_object_points(cols, rows, args.square_m), np.arange(cols * rows)

        def detect(gray: Any) -> View | None:
            c = find_board_corners(gray, cols, rows)
            return None if c is None else (obj, c, ids)
    left, size, skipped_l = _corners(args.images, detect)
    views_l = [c for c in left if c is not None]
    try:
        cal_l = calibrate_intrinsics([v[0] for v in views_l], [v[1] for v in views_l], size, opts)
    except ValueError as exc:
        raise SlopewatchError(f"left camera: {exc} (board {cols}x{rows} not found in the others)") from None
    out: dict[str, Any] = {"board": [cols, rows], "square_m": args.square_m, "left": _report(cal_l, skipped_l),
                           "target": "chessboard" if args.charuco_marker_m is None else "charuco"}
    cal_r = None
    if args.right_images:
        if len(args.right_images) != len(args.images):
            raise SlopewatchError(f"{len(args.images)} left but {len(args.right_images)} right images: "
                                  "give them in pairs, same order")
        right, size_r, skipped_r = _corners(args.right_images, detect)
        if size_r != size:
            raise SlopewatchError(f"right images are {size_r[0]}x{size_r[1]} px, left {size[0]}x{size[1]} px")
        views_r = [c for c in right if c is not None]
        try:
            cal_r = calibrate_intrinsics([v[0] for v in views_r], [v[1] for v in views_r], size, opts)
        except ValueError as exc:
            raise SlopewatchError(f"right camera: {exc}") from None
        pairs = [p for a, b in zip(left, right, strict=True) if a is not None and b is not None
                 and (p := _common(a, b)) is not None]
        try:
            st = stereo_calibrate([p[0] for p in pairs], [p[1] for p in pairs], [p[2] for p in pairs], size,
                                  cal_l.model, cal_r.model)
        except ValueError as exc:
            raise SlopewatchError(f"stereo: {exc}") from None
        out["right"] = _report(cal_r, skipped_r)
        out["stereo"] = {"views": st.views, "rms_px": st.rms_px, "baseline_m": st.baseline_m,
                         "rotation": st.rotation.tolist(), "translation_m": st.translation_m.tolist(),
                         "convention": "x_right = R x_left + T (OpenCV camera frames)"}
    if args.site:
        new = {"station_id": args.station_id} if args.station_id else None
        update_site_camera(args.site, args.camera, _model_dict(cal_l.model), new)
        written = [args.camera]
        if cal_r is not None and args.right_camera:
            update_site_camera(args.site, args.right_camera, _model_dict(cal_r.model), new)
            written.append(args.right_camera)
        out["written"] = {"site": str(args.site), "cameras": written}
    if args.json:
        print_json(out)
    else:
        m = cal_l.model
        print(f"left: f {m.fx_px:.2f} px, c ({m.cx_px:.2f}, {m.cy_px:.2f}), k1 {m.k1:.4f} k2 {m.k2:.4f}; "
              f"{cal_l.views} views, RMS {cal_l.rms_px:.3f} px; skipped {len(skipped_l)}")
        if "stereo" in out:
            print(f"stereo: baseline {out['stereo']['baseline_m']:.4f} m, RMS {out['stereo']['rms_px']:.3f} px")
        if "written" in out:
            print(f"written to {args.site}: {', '.join(out['written']['cameras'])}")
    return 0 if np.isfinite(cal_l.rms_px) else 1
