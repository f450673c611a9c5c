"""Forward intersection: the point closest to a bundle of rays, in the least-squares sense."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def intersect_rays(centres: FloatArray, directions: FloatArray) -> FloatArray:
    """Points (N, 3) closest to each bundle of C rays: centres (C, 3), directions (C, N, 3), any length.

    Minimises the sum of squared distances to the rays (the normal equations sum (I - d d^T) x = sum
    (I - d d^T) c over the cameras); NaN where a bundle holds a non-finite ray or its rays are parallel.
    """
    c = np.asarray(centres, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    proj = np.eye(3)[None, None] - d[..., :, None] * d[..., None, :]  # (C, N, 3, 3)
    a = proj.sum(axis=0)
    b = np.einsum("cnij,cj->ni", proj, c)
    n = a.shape[0]
    out = np.full((n, 3), np.nan)
    ok = np.all(np.isfinite(a.reshape(n, 9)), axis=1) & np.all(np.isfinite(b), axis=1)
    ok[ok] = np.abs(np.linalg.det(a[ok])) > 1e-12  # parallel rays: no single closest point
    if ok.any():
        out[ok] = np.linalg.solve(a[ok], b[ok][..., None])[..., 0]
    return out
