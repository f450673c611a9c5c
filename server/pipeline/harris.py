"""Harris corners (seed 000 eqs. 7-9) with non-maximum suppression, restricted to changed areas.

Gradients Ix, Iy come from first-order Gaussian-derivative filters (scale ``sigma_d_px``); the products
Ix^2, Ix Iy, Iy^2 form M1 (eq. 7); smoothing them with a Gaussian of scale ``sigma_i_px`` gives M2 (eq. 8);
the corner response is CRF = det(M2) - r trace(M2)^2 (eq. 9, r between 0.04 and 0.06). A pixel is a feature
when CRF exceeds the threshold k and it is the maximum of its (2 nms_radius + 1)^2 neighbourhood.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from server.pipeline.grid import BoolArray, FloatArray


@dataclass(frozen=True)
class HarrisParams:
    """Harris settings; each value and why."""

    sigma_d_px: float = 1.0  # derivative scale: 1 px keeps the finest ortho texture (grain, pebbles)
    sigma_i_px: float = 2.0  # integration scale (eq. 8): 2 x sigma_d, the usual Harris-Laplace ratio
    r: float = 0.04  # eq. 9: the seed gives 0.04-0.06; the low end keeps more edge-like corners on rock
    k_relative: float = 0.01  # k = 1 % of the strongest response in the area: scale-free across light
    nms_radius_px: int = 3  # features at least 3 px apart: dense enough for 2 x 2 m medians at 0.25 m cells
    max_features: int = 3000  # bound on work per epoch; strongest first
    border_px: int = 0  # keep this far from the image edge (set by the matcher to template + search)


def harris_response(image: FloatArray, params: HarrisParams | None = None) -> FloatArray:
    """Corner response function CRF (eq. 9) of a grey image; NaN cells count as flat."""
    p = params or HarrisParams()
    img = np.where(np.isfinite(image), image, np.nanmean(image) if np.isfinite(image).any() else 0.0)
    ix = ndimage.gaussian_filter(img, p.sigma_d_px, order=(0, 1))
    iy = ndimage.gaussian_filter(img, p.sigma_d_px, order=(1, 0))
    a = ndimage.gaussian_filter(ix * ix, p.sigma_i_px)  # eq. 8: M2 = M1 (x) phi
    b = ndimage.gaussian_filter(ix * iy, p.sigma_i_px)
    c = ndimage.gaussian_filter(iy * iy, p.sigma_i_px)
    return np.asarray(a * c - b * b - p.r * (a + c) ** 2, dtype=np.float64)


def harris_features(image: FloatArray, region: BoolArray | None = None,
                    params: HarrisParams | None = None) -> NDArray[np.int64]:
    """(N, 2) integer (col, row) of Harris features inside region, strongest first."""
    p = params or HarrisParams()
    crf = harris_response(image, p)
    allowed = np.isfinite(image) if region is None else (region & np.isfinite(image))
    if p.border_px > 0:
        b = p.border_px
        edge = np.zeros_like(allowed)
        edge[b:-b, b:-b] = True
        allowed &= edge
    if not allowed.any():
        return np.zeros((0, 2), dtype=np.int64)
    k = p.k_relative * float(np.max(crf[allowed]))
    if k <= 0:
        return np.zeros((0, 2), dtype=np.int64)
    size = 2 * p.nms_radius_px + 1
    local_max = crf == ndimage.maximum_filter(crf, size=size, mode="nearest")
    rows, cols = np.nonzero(allowed & local_max & (crf > k))
    order = np.argsort(-crf[rows, cols], kind="stable")[: p.max_features]
    return np.column_stack([cols[order], rows[order]]).astype(np.int64)
