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

Issue #29.3 (foreign pictures, quarter scale: 5.6 % of stable ground flagged in 362 small regions at 20 %
recall; the twin's own quarter scale: 5.9 % at 44 %) adds two steps that follow the measured precision:
- the coherent test: the difference (winsorised at max(4 sigma, 2 threshold_m), so that a blunder cannot
  pass for motion) averaged over about coherent_window_m, against max(threshold_m - recall_z sigma_c,
  k_sigma_smoothed sigma_c), sigma_c the NMAD of that average on stable ground (which carries the noise's
  spatial correlation): a slope moving 5 cm over metres is found where single cells are too noisy to show it;
- the region test: each candidate region, grown by half the coherent window so that its statistic includes
  the cells around it that did not pass (the cells picked for being large are a biased sample; grown, a
  cluster of noise averages back towards zero and a moved area does not), is changed only when its mean
  difference is significant: |mean| > z sigma_local sqrt(a / n), n the grown region's cells, a the
  correlation area in cells (the coherent window's cells times (sigma_c / sigma)^2, at least 1), sigma_local
  the NMAD of the unflagged cells in blocks of about local_window_m around it; or when its mean squared
  difference over sigma_local^2 exceeds 1 by z sqrt(2 a / n) (ground moving along its own rough surface
  changes by + and - several cm with a zero mean: the quarter test's case). z is region_z, raised (up to
  region_z_max) until the regions lying on the stable ground cover at most max_false_fraction of it: the
  stable ground is the null sample that calibrates the test where the noise is kinder or harsher than
  Gaussian. Kept regions are filled (enclosed cells) and grown by region_edge_cells into the cells beside them
  whose difference has the region's sign and is within half a local sigma of threshold_m or beyond.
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
    # issue #29.3 (module docstring). The coherent test's window, the odd number of cells nearest (0 = off;
    # off under 3 cells)
    coherent_window_m: float = 5.0
    region_test: bool = True
    region_z: float = 4.0  # the region's mean must exceed this many of its standard errors
    # the calibration's ceiling: quarter-size flank layout, 12 -> 20: false area 2.12 -> 1.29 % at recall 98 %
    region_z_max: float = 20.0
    max_false_fraction: float = 0.005  # of the stable cells, left to regions there by the calibrated z
    local_window_m: float = 25.0  # blocks of the local sigma
    # accepted regions grow by this many cells into neighbours changing their way (module docstring): their
    # edge cells, blurred or beside holes, moved with them (quarter-size twin, recall > 5 cm / false area: saxe
    # 95.8 / 0.78 -> 96.7 / 0.98 %, flank 94.8 / 1.07 -> 95.6 / 0.82 % with region_z_max 20; unconditional:
    # 98.7 / 1.78 and 98.2 / 1.29 %, but on noisy grids it grows the noise regions that passed too)
    region_edge_cells: int = 1
    coherent_max_m: float = 40.0  # the coherent test's largest window (doubling from coherent_window_m)


@dataclass(frozen=True)
class RegionTest:
    """What the region test did: candidate regions, those kept, the z used, the correlation area (cells)."""

    candidates: int
    kept: int
    z: float
    correlation_cells: float
    sigma_coherent_m: float
    coherent_threshold_m: float  # the coherent test's threshold on the window mean (NaN: test off)
    coherent_window_cells: int
    stable_false_fraction: float  # of the stable cells, in kept regions

    def as_dict(self) -> dict[str, float | int | None]:
        """JSON-ready numbers (NaN as None)."""
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class ChangeMask:
    """Changed cells, the threshold used, sigma, and the kept regions."""

    mask: BoolArray
    threshold_m: FloatArray
    sigma_m: float
    regions: int
    changed_area_m2: float
    quarter_window_cells: int = 0  # the quarter test's window width (0 = off: quarter_window_m 0, cells too large)
    region_test: RegionTest | None = None


def smoothing_cells(cell_m: float, smooth_m: float) -> int:
    """The odd median-filter width (cells) nearest to smooth_m; 1 = no smoothing."""
    n = smooth_m / cell_m if cell_m > 0 else 1.0
    return max(1, 2 * round((n - 1.0) / 2.0) + 1)


def percentile_above(values: FloatArray, percentile: float, size: int, level: float) -> BoolArray:
    """ndimage.percentile_filter(values, percentile, size, mode="constant") > level, by counting.

    The window's value at the filter's rank exceeds level exactly when at least (size^2 - rank) of its cells
    do (cells beyond the grid count as 0, as the filter's constant mode pads), so a box count of the cells
    above level (an integral image, exact) answers it without sorting each window: 0.4 s -> 0.03 s on the
    full-res twin's grid. NaN values (no order) take the filter itself.
    """
    if np.isnan(values).any() or level < 0.0:
        return np.asarray(ndimage.percentile_filter(values, percentile, size=size, mode="constant") > level)
    n = size * size
    rank = n - 1 if percentile == 100.0 else int(float(n) * percentile / 100.0)  # as scipy's _rank_filter
    above = (values > level).astype(np.int64)
    h, w = above.shape
    lo = size // 2  # the window of output i covers inputs i - size // 2 .. i - size // 2 + size - 1
    s = np.zeros((h + size, w + size), np.int64)
    s[lo + 1 : lo + 1 + h, lo + 1 : lo + 1 + w] = above
    s = s.cumsum(axis=0).cumsum(axis=1)  # s[a, b]: the cells above level in rows < a - lo, cols < b - lo
    count = s[size:, size:] - s[:h, size:] - s[size:, :w] + s[:h, :w]
    return np.asarray(count >= n - rank)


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
            upper_passes = percentile_above(ratio, 100.0 * (1.0 - p.quarter_fraction), width_q, 1.0)
            measured = ndimage.uniform_filter(finite.astype(np.float64), size=width_q, mode="constant")
            raw |= finite & (measured >= 0.5) & upper_passes
        thr = np.minimum(thr, thr_cell)
    region: RegionTest | None = None
    if p.region_test or p.coherent_window_m > 0:
        raw, thr, region = _coherent_and_region_tests(difference, filled, finite, raw, thr, stable, sigma,
                                                      sigma_cell_m, cell_m, p)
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
                      changed_area_m2=float(np.count_nonzero(mask) * cell_area_m2), quarter_window_cells=width_q,
                      region_test=region)


def _local_sigma(filled: FloatArray, usable: BoolArray, block: int, fallback: float) -> FloatArray:
    """NMAD of the usable cells in blocks of block x block cells (fallback where a block has under 30)."""
    rows, cols = filled.shape
    out = np.full((rows, cols), fallback)
    for r0 in range(0, rows, block):
        for c0 in range(0, cols, block):
            sel = usable[r0:r0 + block, c0:c0 + block]
            if np.count_nonzero(sel) >= 30:
                out[r0:r0 + block, c0:c0 + block] = nmad(filled[r0:r0 + block, c0:c0 + block][sel])
    return out


def _window_mean(wins: FloatArray, finite: BoolArray, usable_stable: BoolArray | None, sigma: float,
                 sigma_cell_m: FloatArray | None, width: int, source: str) -> tuple[FloatArray, float]:
    """Mean of the measured cells in width x width windows (at least half measured) and its noise (m)."""
    num = ndimage.uniform_filter(np.where(finite, wins, 0.0), size=width, mode="constant")
    den = ndimage.uniform_filter(finite.astype(np.float64), size=width, mode="constant")
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(den >= 0.5, num / den, np.nan)
    if source == "stable" and usable_stable is not None and np.isfinite(mean[usable_stable]).any():
        return mean, nmad(mean[usable_stable & np.isfinite(mean)])
    if source == "cell" and sigma_cell_m is not None:
        return mean, float(np.nanmedian(sigma_cell_m)) / width  # independent cells: the mean's standard error
    return mean, sigma / width


def _coherent_and_region_tests(difference: FloatArray, filled: FloatArray, finite: BoolArray, raw: BoolArray,
                               thr: FloatArray, stable: BoolArray | None, sigma: float,
                               sigma_cell_m: FloatArray | None, cell_m: float,
                               p: ChangeMaskParams) -> tuple[BoolArray, FloatArray, RegionTest | None]:
    """The coherent test (adds cells) and the region test (drops regions), module docstring: (raw, thr, report)."""
    usable_stable = None if stable is None else stable & finite
    if not np.isfinite(sigma):
        sigma = nmad(difference[finite]) if finite.any() else float("nan")
    if not np.isfinite(sigma) or sigma <= 0:
        return raw, thr, None
    clip = max(4.0 * sigma, 2.0 * p.threshold_m)
    wins = np.clip(filled, -clip, clip)
    wc = smoothing_cells(cell_m, p.coherent_window_m) if p.coherent_window_m > 0 else 1
    wa = max(wc, 3)  # the window of the correlation estimate
    mean_c, sigma_c = _window_mean(wins, finite, usable_stable, sigma, sigma_cell_m, wa, p.sigma_source)
    corr = float(np.clip(wa * wa * (sigma_c / sigma) ** 2, 1.0, wa * wa))
    thr_c = float("nan")
    if wc >= 3:
        # the window and its doubles up to a quarter of the grid: a larger mean is known better and finds a
        # smaller change over a larger area
        width, scale_mean, scale_sigma = wc, mean_c, sigma_c
        while True:
            t = max(p.threshold_m - p.recall_z * scale_sigma, p.k_sigma_smoothed * scale_sigma)
            thr_c = t if not np.isfinite(thr_c) else min(thr_c, t)
            hit = finite & np.isfinite(scale_mean) & (np.abs(np.nan_to_num(scale_mean)) > t)
            if width > wc:  # a larger window blurs the edges: the cell's own window must agree, at 1 sigma
                hit &= np.nan_to_num(mean_c * np.sign(scale_mean)) > sigma_c
            raw = raw | hit
            width = 2 * width + 1
            if width > min(difference.shape) // 4 or width * cell_m > p.coherent_max_m:
                break
            scale_mean, scale_sigma = _window_mean(wins, finite, usable_stable, sigma, sigma_cell_m, width,
                                                   p.sigma_source)
    if not p.region_test or not raw.any():
        return raw, thr, RegionTest(0, 0, p.region_z, corr, sigma_c, thr_c, wc if wc >= 3 else 0, 0.0)
    grow = max(1, wa // 2)
    regions, n = ndimage.label(raw, structure=np.ones((3, 3), dtype=bool))
    # each region grown by `grow` cells: a cell near candidates belongs to the nearest one's region
    dist, (ir, ic) = ndimage.distance_transform_edt(~raw, return_indices=True)
    labels = np.where(dist <= grow, regions[ir, ic], 0)
    block = max(8, round(p.local_window_m / cell_m))
    local = np.maximum(_local_sigma(filled, finite & ~raw, block, sigma), 0.5 * sigma)
    idx = labels.ravel()
    on = finite.ravel() & (idx > 0)
    count = np.bincount(idx[on], minlength=n + 1).astype(np.float64)
    total = np.bincount(idx[on], weights=wins.ravel()[on], minlength=n + 1)
    sig_sum = np.bincount(idx[on], weights=local.ravel()[on], minlength=n + 1)
    energy = np.bincount(idx[on], weights=(wins / local).ravel()[on] ** 2, minlength=n + 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_r = total / count
        sig_r = (sig_sum / count) * np.sqrt(corr / count)
        # the mean (a surface that rose or sank) or the energy (ground moving along its own rough surface:
        # + and - several cm, mean zero), each against its standard error under noise alone
        z = np.fmax(np.abs(mean_r) / sig_r, (energy / count - 1.0) / np.sqrt(2.0 * corr / count))
    z[0] = 0.0
    z = np.nan_to_num(z, nan=0.0)
    z_used = p.region_z
    stable_frac = 0.0
    if usable_stable is not None and usable_stable.any():
        n_stable = float(np.count_nonzero(usable_stable))
        raw_stable = np.bincount(idx[(raw & usable_stable).ravel()], minlength=n + 1).astype(np.float64)
        raw_stable[0] = 0.0
        # raise z until the flagged cells on stable ground are at most max_false_fraction of it
        order = np.argsort(-z)
        flagged = np.cumsum(raw_stable[order])
        over = flagged > p.max_false_fraction * n_stable
        if over.any():
            first = int(np.argmax(over))  # the region whose admission would exceed the budget
            z_used = float(min(max(p.region_z, np.nextafter(z[order[first]], np.inf)), p.region_z_max))
        keep_l = z >= z_used
        stable_frac = float(raw_stable[keep_l].sum() / n_stable)
    keep_l = z >= z_used
    keep_l[0] = False
    candidates, kept = n, int(np.count_nonzero(keep_l))
    raw = ndimage.binary_fill_holes(raw & keep_l[regions]) & finite  # enclosed by a changed region: changed
    for _ in range(p.region_edge_cells):
        # a significant region's edge cells (blurred, beside holes) moved with it where they change its way
        acc, m = ndimage.label(raw, structure=np.ones((3, 3), dtype=bool))
        if not m:
            break
        sums = np.bincount(acc.ravel(), weights=np.where(raw, wins, 0.0).ravel(), minlength=m + 1)
        ring = ndimage.binary_dilation(raw, structure=np.ones((3, 3), bool)) & ~raw & finite
        _, (jr, jc) = ndimage.distance_transform_edt(~raw, return_indices=True)
        way = np.sign(sums)[acc[jr, jc]]
        # ... and could have changed by threshold_m: within half a local sigma of it
        raw = raw | (ring & (filled * way > np.maximum(p.threshold_m - 0.5 * local, 0.0)))
    return raw, thr, RegionTest(candidates, kept, z_used, corr, sigma_c, thr_c, wc if wc >= 3 else 0, stable_frac)
