"""Tie points between the two stations' original images: affine-invariant SIFT, ratio test, epipolar RANSAC.

Plain SIFT finds few matches when the two views are foreshortened very differently (a convergent pair);
simulating tilts of each image (ASIFT, OpenCV's AffineFeature) recovers them. On the Belvedere pair
(45 deg convergent, 24 vs 35 mm lenses) plain SIFT gives 52 epipolar inliers, affine SIFT about 500.
Pictures larger than max_side_px are matched downscaled: on the full-res twin (5616 x 3744 px) affine SIFT
took 199 s and 11.3 GB at full size, 20 s and 1.2 GB at 1600 px (3125 ties).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

U8 = NDArray[np.uint8]
Array = NDArray[np.float64]


def _gray(img: U8) -> U8:
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img, np.uint8)


def spread(left_px: Array, score: Array, shape: tuple[int, int], max_points: int) -> NDArray[np.int64]:
    """Indices of at most about max_points points, the best score (lowest) per cell of a regular grid."""
    if len(left_px) <= max_points:
        return np.arange(len(left_px))
    h, w = shape
    cell = max(1.0, float(np.sqrt(h * w / max_points)))
    key = (left_px[:, 1] // cell).astype(np.int64) * (int(w // cell) + 1) + (left_px[:, 0] // cell).astype(np.int64)
    order = np.lexsort((score, key))
    first = np.ones(len(order), bool)
    first[1:] = key[order][1:] != key[order][:-1]
    return np.sort(order[first])


def _downscaled(img: U8, max_side_px: int) -> tuple[U8, float]:
    """The grey picture shrunk (area averaging) so that its longer side is at most max_side_px, and the scale."""
    grey = _gray(img)
    scale = min(1.0, max_side_px / max(grey.shape[:2]))
    if scale == 1.0:
        return grey, 1.0
    size = (max(1, round(grey.shape[1] * scale)), max(1, round(grey.shape[0] * scale)))
    return np.asarray(cv2.resize(grey, size, interpolation=cv2.INTER_AREA), np.uint8), scale


def affine_tie_points(left: U8, right: U8, keypoints_per_view: int = 2000, ratio: float = 0.8,
                      epipolar_px: float = 1.0, max_ties: int = 1500, seed: int = 0,
                      max_side_px: int = 1600) -> tuple[Array, Array]:
    """(N, 2) left and (N, 2) right pixel positions of matches consistent with one fundamental matrix.

    keypoints_per_view bounds SIFT on each simulated tilt; the ratio test is Lowe's; epipolar_px is the
    MAGSAC inlier threshold (pixels of the matched images); at most about max_ties are returned, spread
    over the left image (the most distinctive match per grid cell). Pictures with a side longer than
    max_side_px are matched downscaled to it; positions are returned in the original pixels either way.
    Raises ValueError below 8 matches.
    """
    cv2.setRNGSeed(seed)
    det = cv2.AffineFeature.create(cv2.SIFT.create(keypoints_per_view, contrastThreshold=0.01))
    small_left, s_left = _downscaled(left, max_side_px)
    small_right, s_right = _downscaled(right, max_side_px)
    ka, da = det.detectAndCompute(small_left, None)
    kb, db = det.detectAndCompute(small_right, None)
    if da is None or db is None or len(ka) < 8 or len(kb) < 8:
        raise ValueError("too few keypoints in the images to tie them (blank, fogged or night pictures?)")
    flann = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
    pairs = [m for m in flann.knnMatch(da, db, 2) if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if len(pairs) < 8:
        raise ValueError(f"only {len(pairs)} distinctive matches between the images: do they overlap?")
    pa = np.array([ka[m[0].queryIdx].pt for m in pairs], float)
    pb = np.array([kb[m[0].trainIdx].pt for m in pairs], float)
    score = np.array([m[0].distance / m[1].distance for m in pairs])
    # the simulated tilts detect one corner several times: keep one match per (left, right) position pair
    _, first = np.unique(np.round(np.hstack([pa, pb]), 1), axis=0, return_index=True)
    first = np.sort(first)
    pa, pb, score = pa[first], pb[first], score[first]
    if len(pa) < 8:
        raise ValueError(f"only {len(pa)} distinct matches between the images: do they overlap?")
    _, inl = cv2.findFundamentalMat(pa, pb, cv2.USAC_MAGSAC, epipolar_px, 0.999, 10000)
    keep = np.zeros(len(pa), bool) if inl is None else inl.ravel() > 0
    if keep.sum() < 8:
        raise ValueError(f"only {int(keep.sum())} matches agree on one epipolar geometry: the images do not "
                         "show the same scene")
    pa, pb, score = pa[keep], pb[keep], score[keep]
    best = spread(pa, score, small_left.shape[:2], max_ties)
    # pixel centres kept: u = (u_small + 0.5) / scale - 0.5
    return (pa[best] + 0.5) / s_left - 0.5, (pb[best] + 0.5) / s_right - 0.5
