"""Outliers in a dense vector field: the normalised median test (Westerweel & Scarano 2005, PIV's usual filter).

A vector is compared with the median of its nearest neighbours: r = |d - median(d_j)|, normalised by the
neighbours' own scatter about that median, r_m = median_j |d_j - median(d_j)|, plus eps for fields that are
locally uniform to below the matching noise. A vector with r / (r_m + eps) above the threshold (2 in the paper)
disagrees with every neighbour by more than they disagree among themselves: a wrong correlation peak.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from server.pipeline.grid import BoolArray, FloatArray

MIN_NEIGHBOURS = 4  # fewer neighbours within reach: no judgement, the vector is kept


def median_test(start_m: FloatArray, delta_m: FloatArray, eps_m: float, radius_m: float,
                threshold: float = 2.0, neighbours: int = 8) -> BoolArray:
    """True for the vectors that pass: (N, 2|3) starts (the first two columns are used), (N, 3) moves."""
    n = len(start_m)
    keep = np.ones(n, dtype=bool)
    if n <= MIN_NEIGHBOURS:
        return keep
    k = min(neighbours, n - 1)
    dist, idx = cKDTree(start_m[:, :2]).query(start_m[:, :2], k=k + 1, distance_upper_bound=radius_m)
    dist, idx = dist[:, 1:], idx[:, 1:]  # the first hit is the vector itself
    near = np.isfinite(dist)
    judged = near.sum(axis=1) >= MIN_NEIGHBOURS
    nb = np.where(near, idx, 0)
    moves = np.where(near[..., None], delta_m[nb], np.nan)  # (N, k, 3)
    med = np.nanmedian(moves[judged], axis=1)
    r = np.linalg.norm(delta_m[judged] - med, axis=1)
    r_m = np.nanmedian(np.linalg.norm(moves[judged] - med[:, None, :], axis=2), axis=1)
    keep[judged] = r / (r_m + eps_m) <= threshold
    return keep
