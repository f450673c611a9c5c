"""Fitting the slope frame (seed 000 eqs. 1-3) to a reference surface, robust to vegetation and blunders."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from shared.geometry.slope_frame import SlopeFrame

Array = NDArray[np.float64]


def fit_slope_frame(xyz_m: Array, rng: np.random.Generator | int, max_points: int = 200_000,
                    iterations: int = 3, k_sigma: float = 3.0) -> SlopeFrame:
    """Least-squares plane (eq. 1) through a subsample of the points, refitted without > k_sigma residuals.

    The frame's origin is the centroid of the inliers (the foot point), Ze the outward normal, Xe along
    strike (eq. 2), Ye = Ze x Xe (eq. 3, right-handed), as shared.geometry.slope_frame defines them.
    """
    pts = np.asarray(xyz_m, float)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
        raise ValueError("fitting a slope plane needs at least 3 points as an (N, 3) array")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    if len(pts) > max_points:
        pts = pts[np.unique(gen.integers(0, len(pts), max_points))]  # a subsample without a full permutation
    frame = SlopeFrame.fit(pts)
    for _ in range(iterations):
        w = frame.to_slope(pts)[:, 2]
        scale = 1.4826 * float(np.median(np.abs(w - np.median(w))))
        keep = np.abs(w) <= k_sigma * max(scale, 1e-6)
        if keep.sum() < 3 or keep.all():
            break
        pts = pts[keep]
        frame = SlopeFrame.fit(pts)
    return frame
