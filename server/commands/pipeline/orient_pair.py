"""`slopewatch pipeline orient-pair`: both cameras' orientations adjusted together from GCPs and tie points."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from server.commands.pipeline._calibration_io import read_points_csv, write_orientations
from server.epoch.files import load_site_camera, read_image
from server.pipeline.pair_adjustment import PairAdjustment, adjust_pair, midpoint
from server.pipeline.rectify import rectifying_rotation, row_difference_px
from server.pipeline.tie_points import affine_tie_points
from server.products.pointcloud_txt import write_points_txt
from shared.clitools import print_json
from shared.errors import SlopewatchError
from shared.geometry.camera import Camera, camera_from_site

NAME = "orient-pair"
HELP = ("adjust the left and right orientations together from GCPs and tie points between two pictures "
        "(start: each camera's resection); optionally into site.toml")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Command-line options."""
    parser.add_argument("--site", required=True, help="site.toml with both cameras' calibration and orientation")
    parser.add_argument("--left-camera", required=True, help="left camera key in site.toml")
    parser.add_argument("--right-camera", required=True, help="right camera key in site.toml")
    parser.add_argument("--left", required=True, help="left picture (original, distorted)")
    parser.add_argument("--right", required=True, help="right picture of the same instant")
    parser.add_argument("--gcps", required=True, help="CSV label,X,Y,Z (world metres)")
    parser.add_argument("--left-points", required=True, help="CSV label,x,y: GCPs in the left picture (pixels)")
    parser.add_argument("--right-points", required=True, help="CSV label,x,y: GCPs in the right picture (pixels)")
    parser.add_argument("--check", action="append", default=[], metavar="LABEL",
                        help="leave this GCP out of the adjustment and report its error (repeatable)")
    parser.add_argument("--gcp-sigma-px", type=float, default=0.3, help="GCP image measurement sigma, pixels")
    parser.add_argument("--tie-sigma-px", type=float, default=0.7, help="tie point sigma, pixels")
    parser.add_argument("--ties-out", help="write the tie points' world coordinates here (TXT x y z r g b)")
    parser.add_argument("--write", action="store_true", help="write both orientations into site.toml")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _row_error_px(left: Camera, right: Camera, ta: np.ndarray, tb: np.ndarray) -> float:
    """Median |row difference| of tie points in the rectified pair: what dense matching along rows suffers."""
    return float(np.median(np.abs(row_difference_px(left, right, ta, tb))))


def _or_none(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def _camera_report(before: Camera, after: Camera) -> dict[str, Any]:
    turn = after.pose.r_cw @ before.pose.r_cw.T
    angle = float(np.degrees(np.arccos(np.clip((np.trace(turn) - 1.0) / 2.0, -1.0, 1.0))))
    o, p, k = after.pose.opk_deg
    return {"centre_m": [float(v) for v in after.pose.centre_m], "attitude_deg": {"omega": o, "phi": p, "kappa": k},
            "moved_m": float(np.linalg.norm(after.pose.centre_m - before.pose.centre_m)), "rotated_deg": angle}


def report(res: PairAdjustment, before: tuple[Camera, Camera], labels: list[str], used: np.ndarray,
           xyz: np.ndarray, uv: tuple[np.ndarray, np.ndarray], ties: tuple[np.ndarray, np.ndarray],
           keep: np.ndarray) -> dict[str, Any]:
    """JSON-ready description of the adjustment, with check points triangulated from the adjusted pair."""
    check = midpoint(res.left, res.right, uv[0][~used], uv[1][~used])
    r = res.tie_residual_px[np.isfinite(res.tie_residual_px)]  # NaN: ties left out of the adjustment
    gcp_res = np.hypot(res.gcp_residual_px[..., 0], res.gcp_residual_px[..., 1])  # (2, used GCPs)
    return {
        "cameras": {"left": _camera_report(before[0], res.left), "right": _camera_report(before[1], res.right)},
        "baseline_m": float(np.linalg.norm(res.right.pose.centre_m - res.left.pose.centre_m)),
        "control_points": [{"label": lab, "left_residual_px": _or_none(gcp_res[0, i]),
                            "right_residual_px": _or_none(gcp_res[1, i])}
                           for i, lab in enumerate(np.array(labels)[used])],
        "check_points": [{"label": lab, "error_m": dict(zip("xyz", (float(v) for v in e - t), strict=True)),
                          "error_3d_m": float(np.linalg.norm(e - t)),
                          "range_m": float(np.linalg.norm(t - res.left.pose.centre_m))}
                         for lab, e, t in zip(np.array(labels)[~used], check, xyz[~used], strict=True)],
        "tie_points": {"matched": len(keep), "used": int(np.isfinite(res.tie_residual_px).sum()),
                       "residual_px": {"median": float(np.median(r)) if r.size else None,
                                       "p95": float(np.percentile(r, 95)) if r.size else None}},
        "converged": res.converged, "evaluations": res.evaluations,
        "row_error_px": {"before": _row_error_px(*before, *ties), "after": _row_error_px(res.left, res.right, *ties)},
    }


def run(args: argparse.Namespace) -> int:
    """Tie, adjust (dropping ties beyond 3 sigma once), report; write the orientations only when asked."""
    if args.left_camera == args.right_camera:
        raise SlopewatchError(f"--left-camera and --right-camera are both '{args.left_camera}': give the two cameras "
                              "of the pair")
    site, sl = load_site_camera(args.site, args.left_camera)
    sr = site.cameras.get(args.right_camera)
    if sr is None:
        raise SlopewatchError(f"{args.site}: camera '{args.right_camera}' is not one of {sorted(site.cameras)}")
    try:
        before = (camera_from_site(sl), camera_from_site(sr))
    except ValueError as exc:
        raise SlopewatchError(f"{exc}: run `slopewatch pipeline resect --write` for each camera first") from None
    gcps = read_points_csv(args.gcps, ("X", "Y", "Z"))
    img_pts = [read_points_csv(p, ("x", "y")) for p in (args.left_points, args.right_points)]
    if not (0 < args.gcp_sigma_px < np.inf and 0 < args.tie_sigma_px < np.inf):
        raise SlopewatchError(f"--gcp-sigma-px {args.gcp_sigma_px} / --tie-sigma-px {args.tie_sigma_px}: expected "
                              "positive standard deviations in pixels")
    labels = sorted(set(gcps) & (set(img_pts[0]) | set(img_pts[1])))
    both = sorted(set(gcps) & set(img_pts[0]) & set(img_pts[1]))
    unknown = sorted(set(args.check) - set(both))
    if unknown:
        raise SlopewatchError(f"--check {unknown}: not among the GCPs seen in both pictures ({both})")
    xyz = np.array([gcps[k] for k in labels]).reshape(-1, 3)
    nan = np.full(2, np.nan)
    uv_l, uv_r = (np.array([pts.get(k, nan) for k in labels], float).reshape(-1, 2) for pts in img_pts)
    uv = (uv_l, uv_r)
    used = np.array([k not in args.check for k in labels], bool)
    in_both = [k for k in both if k not in args.check]
    if len(in_both) < 3:
        raise SlopewatchError(f"only {len(in_both)} GCPs seen in both pictures are left for the adjustment "
                              f"({', '.join(in_both) or 'none'}): at least 3 are needed")
    if args.ties_out and not Path(args.ties_out).resolve().parent.is_dir():
        raise SlopewatchError(f"--ties-out {args.ties_out}: its folder does not exist")
    try:
        rectifying_rotation(before[0].pose, before[1].pose)
    except ValueError as exc:
        raise SlopewatchError(f"the two orientations do not make a stereo pair: {exc}") from None
    for (name, cam), pts in zip((("left", before[0]), ("right", before[1])), uv, strict=True):
        m = cam.model
        off = np.isfinite(pts).all(1) & ~((pts[:, 0] >= 0) & (pts[:, 0] <= m.width_px) & (pts[:, 1] >= 0)
                                          & (pts[:, 1] <= m.height_px))
        if off.any():
            raise SlopewatchError(f"{name} GCP image points {list(np.array(labels)[off])} lie outside the "
                                  f"{m.width_px}x{m.height_px} px picture of the calibration")
    images = [read_image(p, what) for p, what in ((args.left, "left picture"), (args.right, "right picture"))]
    for img, cam, what in zip(images, before, ("left", "right"), strict=True):
        if img.shape[:2] != (cam.model.height_px, cam.model.width_px):
            raise SlopewatchError(f"{what} picture is {img.shape[1]}x{img.shape[0]} px but its calibration says "
                                  f"{cam.model.width_px}x{cam.model.height_px} px")
    try:
        ta, tb = affine_tie_points(images[0], images[1])
        res = adjust_pair(*before, xyz[used], uv[0][used], uv[1][used], ta, tb, args.gcp_sigma_px, args.tie_sigma_px)
        with np.errstate(invalid="ignore"):  # NaN: a tie left out of the first pass
            keep = res.tie_residual_px <= 3.0 * np.sqrt(2.0) * args.tie_sigma_px  # right residual: both errors
        res = adjust_pair(*before, xyz[used], uv[0][used], uv[1][used], ta[keep], tb[keep], args.gcp_sigma_px,
                          args.tie_sigma_px)
        out = report(res, before, labels, used, xyz, uv, (ta[keep], tb[keep]), keep)
    except ValueError as exc:
        raise SlopewatchError(f"no pair orientation from {args.left} + {args.right}: {exc}") from None
    try:
        json.dumps(out, allow_nan=False)
    except ValueError:
        raise SlopewatchError("the adjustment gave non-finite values (diverged): nothing written") from None
    if args.write and not res.converged:
        raise SlopewatchError(f"the adjustment did not converge in {res.evaluations} evaluations: nothing written "
                              "(too few or too many false tie points?)")
    if args.ties_out:
        ok = np.isfinite(res.tie_xyz_m).all(1)
        px = np.clip(np.round(ta[keep][ok]).astype(int), 0, [images[0].shape[1] - 1, images[0].shape[0] - 1])
        write_points_txt(args.ties_out, res.tie_xyz_m[ok], images[0][px[:, 1], px[:, 0]][:, ::-1].copy(),
                         site.crs_epsg)
        out["ties_written"] = str(Path(args.ties_out))
    if args.write:
        out["written"] = write_orientations(args.site, {args.left_camera: res.left.pose,
                                                        args.right_camera: res.right.pose})
    if args.json:
        print_json(out)
        return 0
    text = [f"baseline {out['baseline_m']:.3f} m; tie points {out['tie_points']['used']}; rectified row error "
            f"{out['row_error_px']['before']:.2f} -> {out['row_error_px']['after']:.2f} px (median)"]
    text += [f"  check {c['label']:>8s} {c['error_3d_m']:.3f} m at {c['range_m']:.0f} m" for c in out["check_points"]]
    print("\n".join(text))
    return 0
