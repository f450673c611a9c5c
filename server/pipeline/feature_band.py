"""A search band from sparse features: SIFT tie points of a rectified pair, their disparities interpolated.

For strongly convergent pairs (the two views foreshortened very differently) a coarse SGBM pass fails; SIFT
copes with the different scale and shear, and its disparities, interpolated over the left image, predict the
surface well enough for a narrow residual search (the right image warped by the prediction).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator
from scipy.spatial import cKDTree

from server.pipeline.rectify import Rectification, original_to_rectified

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]
Array = NDArray[np.float64]


def _gray(img: U8) -> U8:
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img, np.uint8)


def _best_two(dist: Array, axis: int) -> tuple[NDArray[np.int64], Array, Array]:
    """Index of the smallest distance along an axis, the smallest and the second smallest distance."""
    order = np.argsort(dist, axis=axis)
    first = np.take(order, 0, axis=axis)
    d1 = np.take_along_axis(dist, np.expand_dims(first, axis), axis).squeeze(axis)
    if dist.shape[axis] < 2:
        return first, d1, np.full_like(d1, np.inf)
    d2 = np.take_along_axis(dist, np.expand_dims(np.take(order, 1, axis=axis), axis), axis).squeeze(axis)
    return first, d1, d2


def match_rows(pa: Array, da: Array, pb: Array, db: Array, d_lo: float, d_hi: float, row_tol_px: float = 1.5,
               ratio: float = 0.8, band_rows: int = 64) -> tuple[Array, Array]:
    """Mutual, ratio-tested matches between left (pa, da) and right (pb, db) keypoints on the same row.

    Candidates: |row difference| <= row_tol_px and disparity x_left - x_right within [d_lo, d_hi]. Rows are
    processed in bands (the right keypoints of a band plus row_tol_px either side).
    """
    out_a, out_b = [], []
    top = float(max(pa[:, 1].max(initial=0.0), pb[:, 1].max(initial=0.0)))
    for y0 in np.arange(0.0, top + 1.0, band_rows):
        ia = np.flatnonzero((pa[:, 1] >= y0) & (pa[:, 1] < y0 + band_rows))
        ib = np.flatnonzero((pb[:, 1] >= y0 - row_tol_px) & (pb[:, 1] < y0 + band_rows + row_tol_px))
        if ia.size == 0 or ib.size == 0:
            continue
        a, b = da[ia].astype(np.float64), db[ib].astype(np.float64)
        dist = np.sqrt(np.maximum((a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T, 0.0))
        disp = pa[ia, 0][:, None] - pb[ib, 0][None, :]
        ok = (np.abs(pa[ia, 1][:, None] - pb[ib, 1][None, :]) <= row_tol_px) & (disp >= d_lo) & (disp <= d_hi)
        dist[~ok] = np.inf
        j, d1, d2 = _best_two(dist, 1)
        i_back, _, _ = _best_two(dist, 0)
        good = np.isfinite(d1) & (d1 < ratio * d2) & (i_back[j] == np.arange(ia.size))
        out_a.append(ia[good])
        out_b.append(ib[j[good]])
    if not out_a:
        return np.empty((0, 2)), np.empty((0, 2))
    sel_a, sel_b = np.concatenate(out_a), np.concatenate(out_b)
    return pa[sel_a], pb[sel_b]


def consistent(pts: Array, disp: Array, k: int = 8, tol_px: float = 3.0, slope: float = 0.3) -> NDArray[np.bool_]:
    """Tie points whose disparity agrees with the median of their k nearest neighbours (a gradient limit)."""
    if len(disp) <= k:
        return np.ones(len(disp), bool)
    dist, idx = cKDTree(pts).query(pts, k + 1)
    med = np.median(disp[idx[:, 1:]], axis=1)
    return np.asarray(np.abs(disp - med) <= tol_px + slope * dist[:, 1:].mean(1), bool)


def feature_disparities(rect: Rectification, left: U8, right: U8, d_lo: float, d_hi: float,
                        roi: NDArray[np.bool_] | None = None, max_features: int = 20000,
                        contrast: float = 0.01) -> tuple[Array, Array]:
    """Rectified left positions (N, 2) and disparities (N,) of consistent SIFT tie points (left in roi).

    Keypoints are detected in the original images (no resampling blur, whatever the rectified canvas) and
    matched in rectified coordinates.
    """
    sift = cv2.SIFT.create(nfeatures=max_features, contrastThreshold=contrast)
    ka, da = sift.detectAndCompute(_gray(left), None)
    kb, db = sift.detectAndCompute(_gray(right), None)
    if da is None or db is None or len(ka) < 2 or len(kb) < 2:
        return np.empty((0, 2)), np.empty(0)
    pa = original_to_rectified(rect, "left", np.array([kp.pt for kp in ka], float))
    pb = original_to_rectified(rect, "right", np.array([kp.pt for kp in kb], float))
    if roi is not None:
        c, r = np.round(pa[:, 0]).astype(np.int64), np.round(pa[:, 1]).astype(np.int64)
        ok = (c >= 0) & (c < roi.shape[1]) & (r >= 0) & (r < roi.shape[0])
        ok[ok] = roi[r[ok], c[ok]]
        pa, da = pa[ok], da[ok]
    a, b = match_rows(pa, np.asarray(da, float), pb, np.asarray(db, float), d_lo, d_hi)
    disp = a[:, 0] - b[:, 0]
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
