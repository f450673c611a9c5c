"""Change mask (seed 000 sect. 3.1 (1)): |difference| above 5 cm or k sigma, kept where the area is large enough.

sigma is either the NMAD of the difference on stable ground (one number per epoch) or the per-cell
precision of the two surface models, sqrt(sigma_ref^2 + sigma_new^2). The threshold per cell is
max(threshold_m, k * sigma): the seed sets 5 cm or "two times the standard deviation", whichever the data
allow; taking the larger never flags noise as change. Connected regions (8-neighbourhood) smaller than
``min_area_m2`` are dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from server.pipeline.dem_difference import nmad
from server.pipeline.grid import BoolArray, FloatArray


@dataclass(frozen=True)
class ChangeMaskParams:
    """Detection settings (see module docstring for why)."""

    threshold_m: float = 0.05  # seed 000: "5 cm", also the project's detection requirement
    k_sigma: float = 2.0  # seed 000: "two times the standard deviation"
    min_area_m2: float = 4.0  # one 2 x 2 m output cell (seed 001): on stereo surfaces 1 m^2 let 4 % noise through
    sigma_source: str = "stable"  # "stable" | "cell" | "none"


@dataclass(frozen=True)
class ChangeMask:
    """Changed cells, the threshold used, sigma, and the kept regions."""

    mask: BoolArray
    threshold_m: FloatArray
    sigma_m: float
    regions: int
    changed_area_m2: float


def change_mask(difference: FloatArray, cell_area_m2: float, stable: BoolArray | None = None,
                sigma_cell_m: FloatArray | None = None, params: ChangeMaskParams | None = None) -> ChangeMask:
    """Cells whose |difference| exceeds max(threshold, k sigma), in regions of at least min_area_m2."""
    p = params or ChangeMaskParams()
    finite = np.isfinite(difference)
    sigma = float("nan")
    thr = np.full(difference.shape, p.threshold_m)
    if p.sigma_source == "stable":
        if stable is None or not (stable & finite).any():
            raise ValueError("sigma_source='stable' needs stable cells with a valid difference")
        sigma = nmad(difference[stable & finite])
        thr = np.maximum(thr, p.k_sigma * sigma)
    elif p.sigma_source == "cell":
        if sigma_cell_m is None:
            raise ValueError("sigma_source='cell' needs the per-cell precision")
        sigma = float(np.nanmedian(sigma_cell_m))
        thr = np.maximum(thr, p.k_sigma * np.where(np.isfinite(sigma_cell_m), sigma_cell_m, np.inf))
    elif p.sigma_source != "none":
        raise ValueError(f"unknown sigma_source {p.sigma_source!r}")
    with np.errstate(invalid="ignore"):
        raw = finite & (np.abs(np.where(finite, difference, 0.0)) > thr)
    labels, n = ndimage.label(raw, structure=np.ones((3, 3), dtype=bool))
    min_cells = max(1, int(np.ceil(p.min_area_m2 / cell_area_m2 - 1e-9)))
    if n:
        sizes = np.bincount(labels.ravel(), minlength=n + 1)
        keep_label = sizes >= min_cells
        keep_label[0] = False
        mask = keep_label[labels]
        regions = int(np.count_nonzero(keep_label))
    else:
        mask = raw
        regions = 0
    return ChangeMask(mask=np.asarray(mask, dtype=bool), threshold_m=thr, sigma_m=sigma, regions=regions,
                      changed_area_m2=float(np.count_nonzero(mask) * cell_area_m2))
