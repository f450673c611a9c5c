"""A close-range pair whose baseline runs along the image's columns (issue #29.8), on real pictures.

The Middlebury 2014 Motorcycle pair (tests/data/middlebury-motorcycle-q, SOURCE.txt) with its calibration
scaled by 0.2 (the pictures a 1:5 copy of the scene gives: the object 0.42-1.0 m away, baseline 38.6 mm),
turned by 90 deg with its calibration, through our cameras, rectification and surface_from_pair.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from server.pipeline.match import plain_sgbm
from server.pipeline.rectify import rectify_pair, remap_image, valid_mask
from server.pipeline.stereo_surface import surface_from_pair
from server.pipeline.triangulate import triangulate
from shared.geometry.camera import Camera, CameraModel, Pose

DATA = Path(__file__).parent.parent / "data" / "middlebury-motorcycle-q"
F_PX, CX_PX, CY_PX, DOFFS_PX = 994.978, 311.193, 254.877, 31.086
BASELINE_M = 0.193001 * 0.2
DEPTH_RANGE_M = (0.35, 1.2)
TURN = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # camera axes of a picture turned clockwise


@pytest.fixture(scope="module")
def motorcycle() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left, right picture and the ground-truth disparity (NaN unknown)."""
    left = cv2.imread(str(DATA / "motorcycle_left.png"), cv2.IMREAD_COLOR)
    right = cv2.imread(str(DATA / "motorcycle_right.png"), cv2.IMREAD_COLOR)
    raw = cv2.imread(str(DATA / "disp_left_x64.png"), cv2.IMREAD_UNCHANGED)
    assert left is not None and right is not None and raw is not None
    return left, right, np.where(raw > 0, raw / 64.0, np.nan)


def _cameras(layout: str, h: int, w: int) -> tuple[Camera, Camera]:
    """The published pair's cameras, or the same turned clockwise (world = the published left camera frame)."""
    if layout == "rows":
        return (Camera(CameraModel(w, h, F_PX, F_PX, CX_PX, CY_PX), Pose(np.zeros(3), np.eye(3))),
                Camera(CameraModel(w, h, F_PX, F_PX, CX_PX + DOFFS_PX, CY_PX),
                       Pose(np.array([BASELINE_M, 0, 0]), np.eye(3))))
    return (Camera(CameraModel(h, w, F_PX, F_PX, h - 1 - CY_PX, CX_PX), Pose(np.zeros(3), TURN)),
            Camera(CameraModel(h, w, F_PX, F_PX, h - 1 - CY_PX, CX_PX + DOFFS_PX),
                   Pose(np.array([BASELINE_M, 0, 0]), TURN)))


def _consistent(xyz: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """(share of the truth pixels holding a point within 1 px of the truth, share of points off by > 1 px)."""
    z = xyz[:, 2]
    u = np.rint(F_PX * xyz[:, 0] / z + CX_PX).astype(int)
    v = np.rint(F_PX * xyz[:, 1] / z + CY_PX).astype(int)
    ok = (u >= 0) & (u < gt.shape[1]) & (v >= 0) & (v < gt.shape[0])
    truth = gt[v[ok], u[ok]]
    err = F_PX * BASELINE_M / z[ok] - DOFFS_PX - truth
    known = np.isfinite(truth)
    good = np.zeros(gt.shape, bool)
    good[v[ok][known][np.abs(err[known]) <= 1.0], u[ok][known][np.abs(err[known]) <= 1.0]] = True
    return float(good.sum() / np.isfinite(gt).sum()), float(np.mean(np.abs(err[known]) > 1.0))


@pytest.mark.slow
def test_vertical_baseline_pair_gives_the_surface_of_the_same_pair_along_the_rows(motorcycle):
    left_img, right_img, gt = motorcycle
    h, w = gt.shape
    rows = surface_from_pair(left_img, right_img, *_cameras("rows", h, w), DEPTH_RANGE_M)
    turned = [np.ascontiguousarray(cv2.rotate(i, cv2.ROTATE_90_CLOCKWISE)) for i in (left_img, right_img)]
    cols = surface_from_pair(*turned, *_cameras("columns", h, w), DEPTH_RANGE_M)
    # the turned picture lies on its side in the rectified frame: the canvas must hold all of it
    assert (cols.rect.width_px, cols.rect.height_px) == (w, h)
    assert valid_mask(cols.rect, "left").mean() > 0.99
    good_rows, bad_rows = _consistent(rows.cloud.xyz_m, gt)
    good_cols, bad_cols = _consistent(cols.cloud.xyz_m, gt)
    assert len(cols.cloud) == pytest.approx(len(rows.cloud), rel=0.01)
    assert good_cols == pytest.approx(good_rows, abs=0.01) and bad_cols == pytest.approx(bad_rows, abs=0.01)
    # the range (0.35-1.2 m: 78 px) is searched whole at full resolution: a level at quarter size loses the
    # thin parts (75.5 % within 1 px of the truth)
    assert cols.qc["band"] == "full-range"
    # beside plain SGBM on the same rectified pair: fewer points off by more than 1 px, and at least as many
    # within 1 px of the truth
    rect = rectify_pair(*_cameras("columns", h, w))
    rl, rr = remap_image(turned[0], rect.map_left), remap_image(turned[1], rect.map_right)
    d_lo, d_hi = rect.disparity_for_depth(DEPTH_RANGE_M[1]), rect.disparity_for_depth(DEPTH_RANGE_M[0])
    disp = plain_sgbm(rl, rr, int(np.floor(d_lo)), int(np.ceil(d_hi)))
    plain = triangulate(rect, disp, np.full(disp.shape, 0.02, np.float32), rl, mask=valid_mask(rect, "left"))
    good_plain, bad_plain = _consistent(plain.xyz_m, gt)
    assert bad_cols < bad_plain
    assert good_cols >= good_plain
