"""Change mask (seed 000 sect. 3.1 (1)): |difference| above 5 cm or k sigma, kept where the area is large enough.

sigma is either the NMAD of the difference on stable ground (one number per epoch) or the per-cell
precision of the two surface models, sqrt(sigma_ref^2 + sigma_new^2). The seed sets 5 cm or "two times the
standard deviation", whichever the data allow. Additions so that "changes > 5 cm are found" holds with 95 %
recall instead of about half the time for a change just above 5 cm:
- the test runs on the difference median-filtered over about smooth_m (a landslide moves coherently over
  metres; one cell's noise does not), with sigma_s the NMAD of that smoothed difference on stable ground
  (or the per-cell precision scaled as a median of the window's cells);
- its threshold is max(threshold_m - z sigma_s, k_s sigma_s): a change of exactly threshold_m exceeds it
  with probability Phi(z), and it never drops below k_s sigma_s, so noise is not flagged. On cells larger
  than half of smooth_m there is no median to take, and the test is skipped: it would be the per-cell test
  at a threshold lowered for a Gaussian sigma, which heavy tails break (quarter-size twin, 1.13 m cells, a
  no-motion pair with NMAD 5 mm but RMS 4.5 cm: 4.3 % of the grid flagged with it, 1.6 % without; the
  quarter-size saxe recall is the same either way);
- a cell is changed when either this test or the seed's own per-cell test (max(threshold_m, k sigma)) says
  so: the per-cell test keeps the edges of a moved area that the median filter blurs;
- or when at least quarter_fraction (0.15; the "quarter test" took a quarter at first) of the cells within about
  quarter_window_m pass the per-cell test: ground that moved along its own rough surface changes height by + and
  - several cm from one cell to the next (the Eulerian difference of the micro-relief), which a median cancels
  and the per-cell test sees only in patches. An upper quantile, unlike an RMS, ignores a few gross errors in the
  window (full-res twin, saxe epoch 1, with a quarter: recall > 5 cm 89.6 -> 95.9 %, false area on still ground
  0.02 -> 0.04 %; stable pair 0.04 % flagged both ways).
Connected regions (8-neighbourhood) smaller than ``min_area_m2`` are dropped.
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
    # median filter width, the odd number of cells nearest to this: 3 x 3 on the 0.25-0.28 m grids (5 x 5 lost
    # more edge cells of a moved area on the twin: recall > 5 cm 88 % vs 92 % with 3 x 3)
    smooth_m: float = 0.75
    # one-sided 99.9 %: a change of exactly threshold_m passes the smoothed test 999 times in 1000, which leaves
    # room for the cells the median filter and the minimum area lose at edges (z = 1.645: recall 92 %)
    recall_z: float = 3.09
    # the smoothed field's neighbours are correlated, so its noise comes in clusters: 3 sigma keeps them below
    # the minimum area
    k_sigma_smoothed: float = 3.0
    # the window of the quarter test: the odd number of cells nearest to this (7 x 7 at 0.28 m); 0 = off, and
    # off where that is under quarter_min_cells. Twin, saxe epoch 1, recall > 5 cm: 1.4 m 95.7 %, 2 m
    # 95.9 %, 3 m 95.4 % (the RMS of a 2 m window found 95.4 %, but one 50 cm gross error flags its window)
    quarter_window_m: float = 2.0
    # of the window's cells (holes count as unchanged). Full-res twin, saxe epoch 1, recall > 5 cm / false area
    # on still ground: a half found 91.0 %, a third 94.3 %. Surfaces whose cells take their neighbours' points
    # (surface.py): a quarter 94.2 % / 0.00 %, 0.15 96.3 % / 0.00 % (stable pair 0.00 %), 0.1 97.0 % / 0.15 %;
    # on cells of their own points only 0.15 cost 0.21 % false area (stable pair 0.12 %)
    quarter_fraction: float = 0.15
    # the fraction of 3 x 3 cells is 2 outliers (3 at a quarter), not a fraction of the ground: at a quarter, on
    # the quarter-size twin's no-motion pair (1.13 m cells, 3 x 3) the test took the false area from 2017 to
    # 2718 m^2, and on the full-res stable pair at 1 m cells from 0.43 to 0.83 %
    quarter_min_cells: int = 5


@dataclass(frozen=True)
class ChangeMask:
    """Changed cells, the threshold used, sigma, and the kept regions."""

    mask: BoolArray
    threshold_m: FloatArray
    sigma_m: float
    regions: int
    changed_area_m2: float
    quarter_window_cells: int = 0  # the quarter test's window width (0 = off: quarter_window_m 0, cells too large)


def smoothing_cells(cell_m: float, smooth_m: float) -> int:
    """The odd median-filter width (cells) nearest to smooth_m; 1 = no smoothing."""
    n = smooth_m / cell_m if cell_m > 0 else 1.0
    return max(1, 2 * round((n - 1.0) / 2.0) + 1)


def change_mask(difference: FloatArray, cell_area_m2: float, stable: BoolArray | None = None,
                sigma_cell_m: FloatArray | None = None, params: ChangeMaskParams | None = None) -> ChangeMask:
    """Cells that fail the smoothed, the per-cell or the quarter test (module docstring), in regions >= min_area_m2."""
    p = params or ChangeMaskParams()
    finite = np.isfinite(difference)
    cell_m = float(np.sqrt(cell_area_m2))
    width = smoothing_cells(cell_m, p.smooth_m)
    filled = np.where(finite, difference, 0.0)  # holes count as "no change" in their neighbours' medians
    test = filled if width == 1 else ndimage.median_filter(filled, size=width, mode="nearest")
    sigma = float("nan")
    thr_cell = np.full(difference.shape, p.threshold_m)  # the seed's test on each cell
    thr = thr_cell.copy()  # the test on the smoothed difference
    if p.sigma_source == "stable":
        if stable is None or not (stable & finite).any():
            raise ValueError("sigma_source='stable' needs stable cells with a valid difference")
        sigma = nmad(difference[stable & finite])
        sigma_s = nmad(test[stable & finite])
        thr_cell = np.maximum(thr_cell, p.k_sigma * sigma)
        thr = np.maximum(thr - p.recall_z * sigma_s, p.k_sigma_smoothed * sigma_s)
    elif p.sigma_source == "cell":
        if sigma_cell_m is None:
            raise ValueError("sigma_source='cell' needs the per-cell precision")
        sigma = float(np.nanmedian(sigma_cell_m))
        sig_c = np.where(np.isfinite(sigma_cell_m), sigma_cell_m, np.inf)
        thr_cell = np.maximum(thr_cell, p.k_sigma * sig_c)
        # the standard error of a median of width^2 independent cells (1.2533 sigma / sqrt(n))
        sig_s = sig_c * (1.0 if width == 1 else 1.2533 / width)
        thr = np.maximum(thr - p.recall_z * np.where(np.isfinite(sig_s), sig_s, 0.0), p.k_sigma_smoothed * sig_s)
    elif p.sigma_source != "none":
        raise ValueError(f"unknown sigma_source {p.sigma_source!r}")
    if width == 1:  # no median: the seed's per-cell test alone (module docstring)
        thr = np.full(difference.shape, np.inf)
    with np.errstate(invalid="ignore", divide="ignore"):  # a zero threshold (threshold_m 0, sigma_source none)
        # either test: the smoothed one finds coherent changes just above 5 cm, the per-cell one keeps the
        # edges of a moved area that the median filter blurs
        raw = finite & ((np.abs(test) > thr) | (np.abs(filled) > thr_cell))
        width_q = smoothing_cells(cell_m, p.quarter_window_m) if p.quarter_window_m > 0 else 0
        width_q = width_q if width_q >= p.quarter_min_cells else 0
        if width_q:  # a quarter of the window over its cells' thresholds; windows at least half measured
            ratio = np.where(finite, np.abs(filled) / thr_cell, 0.0)
            upper = ndimage.percentile_filter(ratio, 100.0 * (1.0 - p.quarter_fraction), size=width_q,
                                              mode="constant")
            measured = ndimage.uniform_filter(finite.astype(np.float64), size=width_q, mode="constant")
            raw |= finite & (measured >= 0.5) & (upper > 1.0)
        thr = np.minimum(thr, thr_cell)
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
                      changed_area_m2=float(np.count_nonzero(mask) * cell_area_m2), quarter_window_cells=width_q)
