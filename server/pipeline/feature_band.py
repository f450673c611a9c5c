"""A search band from sparse features: affine-invariant tie points of a pair, their disparities interpolated.

For strongly convergent pairs (the two views foreshortened very differently) a coarse SGBM pass fails; affine
SIFT copes with the different scale and shear, and its disparities, interpolated over the left image, predict
the surface well enough for a narrow residual search (the right image warped by the prediction).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator
from scipy.spatial import cKDTree

from server.pipeline.rectify import Rectification, original_to_rectified
from server.pipeline.tie_points import affine_tie_points

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]
Array = NDArray[np.float64]


def neighbour_planes(pts: Array, disp: Array, idx: NDArray[np.int64], use: NDArray[np.bool_] | None = None) -> Array:
    """(N, 3) disparity plane (value at the point, slope along x, along y) fitted to each point's neighbours.

    idx (N, k) are the neighbours, use marks those allowed to take part; fewer than 3 of them give NaN, and
    neighbours in a line give their median with no slope.
    """
    out = np.full((len(disp), 3), np.nan)
    for i, nb in enumerate(idx):
        nb = nb if use is None else nb[use[nb]]
        if len(nb) < 3:
            continue
        a = np.column_stack([np.ones(len(nb)), pts[nb] - pts[i]])
        coef, _, rank, _ = np.linalg.lstsq(a, disp[nb], rcond=None)
        out[i] = coef if rank == 3 else (np.median(disp[nb]), 0.0, 0.0)
    return out


def _plane_residuals(pts: Array, disp: Array, idx: NDArray[np.int64], use: NDArray[np.bool_]) -> Array:
    """|d - plane(x, y)| per point against its usable neighbours' plane (inf without one)."""
    return np.nan_to_num(np.abs(disp - neighbour_planes(pts, disp, idx, use)[:, 0]), nan=np.inf)


def consistent(pts: Array, disp: Array, k: int = 8, tol_px: float = 3.0, slope: float = 0.1) -> NDArray[np.bool_]:
    """Tie points whose disparity agrees with the plane of their k nearest neighbours (twice, outliers out).

    A plane, not the neighbours' median: in a convergent pair the disparity changes by 1-3 px per pixel
    across the image (Belvedere), and a median test dropped 141 of 246 good ties there. The tolerance grows
    by slope px per px of the neighbours' mean distance (the surface is not a plane).
    """
    if len(disp) <= k:
        return np.ones(len(disp), bool)
    dist, idx = cKDTree(pts).query(pts, k + 1)
    tol = tol_px + slope * dist[:, 1:].mean(1)
    keep = _plane_residuals(pts, disp, idx[:, 1:], np.ones(len(disp), bool)) <= tol
    return np.asarray(_plane_residuals(pts, disp, idx[:, 1:], keep) <= tol, bool)


def feature_disparities(rect: Rectification, left: U8, right: U8, d_lo: float, d_hi: float,
                        roi: NDArray[np.bool_] | None = None, row_tol_px: float = 1.5) -> tuple[Array, Array]:
    """Rectified left positions (N, 2) and disparities (N,) of consistent tie points (left in roi).

    The ties are affine-invariant SIFT matches between the original images (tie_points.py: no resampling
    blur, whatever the rectified canvas); kept are those on the same rectified row (+- row_tol_px: the known
    orientation's epipolar check), with a disparity in [d_lo, d_hi], and agreeing with their neighbours.
    Plain SIFT matched along the rows found 61 ties in the Belvedere area of interest, 10 px (median) off
    the affine ties' surface; too far for a 7 px band.
    """
    try:
        pa, pb = affine_tie_points(left, right, max_ties=5000)
    except ValueError:  # too few keypoints or matches: the caller names the count it needed
        return np.empty((0, 2)), np.empty(0)
    a = original_to_rectified(rect, "left", pa)
    b = original_to_rectified(rect, "right", pb)
    disp = a[:, 0] - b[:, 0]
    ok = (np.abs(a[:, 1] - b[:, 1]) <= row_tol_px) & (disp >= d_lo) & (disp <= d_hi)
    if roi is not None:
        c, r = np.round(a[:, 0]).astype(np.int64), np.round(a[:, 1]).astype(np.int64)
        ok &= (c >= 0) & (c < roi.shape[1]) & (r >= 0) & (r < roi.shape[0])
        ok[ok] = roi[r[ok], c[ok]]
    a, disp = a[ok], disp[ok]
    keep = consistent(a, disp)
    return a[keep], disp[keep]


def interpolate_disparity(pts: Array, disp: Array, shape: tuple[int, int], block: int = 4) -> F32:
    """Disparity over the image: linear inside the tie points' hull, nearest outside, 5 x 5 median-smoothed."""
    h, w = shape
    hb, wb = -(-h // block), -(-w // block)
    gx, gy = np.meshgrid((np.arange(wb) + 0.5) * block - 0.5, (np.arange(hb) + 0.5) * block - 0.5)
    q = np.column_stack([gx.ravel(), gy.ravel()])
    lin = LinearNDInterpolator(pts, disp)(q)
    out = np.where(np.isfinite(lin), lin, NearestNDInterpolator(pts, disp)(q)).reshape(hb, wb).astype(np.float32)
    out = np.asarray(cv2.medianBlur(out, 5), np.float32)
    full = cv2.resize(out, (wb * block, hb * block), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(np.asarray(full, np.float32)[:h, :w])
