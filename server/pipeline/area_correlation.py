"""Area-based matcher to compare with (seed 001 sect. 3.6): NCC of image chips with a sub-pixel peak.

Like IMCORR on shaded relief or orthoimages: chips on a regular grid of the earlier image are searched in
the later one; the normalised cross-correlation peak, refined by parabolas, gives the horizontal move; the
vertical component is the later surface height at the moved point minus the earlier height (2.5D vectors).
Wrong peaks that pass the correlation threshold are then removed by the normalised median test.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from server.pipeline.correspond import EpochGrid, Vectors, patch_height_changes, plane_xy
from server.pipeline.grid import BoolArray, FloatArray
from server.pipeline.similarity import refine_translations, subpixel_peak
from server.pipeline.vector_outliers import median_test


@dataclass(frozen=True)
class AreaCorrelationParams:
    """Settings; each value and why."""

    spacing_px: int = 6  # one vector per 6 px: about the chip radius, so neighbouring chips overlap half
    chip_half_px: int = 10  # 21 x 21 px chips: area matching needs more support than a corner template
    max_displacement_m: float = 0.8  # same search radius as the correspondence matcher
    min_rho: float = 0.6  # IMCORR-style acceptance: weaker peaks are mostly wrong on natural texture
    source: str = "ortho"  # "ortho" or "shaded" (hillshade of the surface, seed 001's ALS/TLS case)
    min_valid: float = 0.9  # stereo grids have holes: a chip may miss up to 10 % of its cells
    # the normalised median test on the finished field (vector_outliers.py): the paper's threshold 2, eps of
    # 0.1 cell as PIV's 0.1 px (about twice the chips' matching noise), neighbours within 3 chip spacings.
    # full-res twin, saxe epoch 2, moves > 0.5 m: 8.8 -> 4.8 cm RMS, 0.3 % of the vectors dropped; None: off
    median_test: float | None = 2.0
    median_test_eps_cells: float = 0.1


def fill_gaps(values: FloatArray, max_gap_cells: int = 3, sigma_cells: float = 1.0) -> FloatArray:
    """Small NaN gaps filled by normalised Gaussian convolution of the valid cells; wide holes stay NaN.

    Stereo grids gridded finer than the point spacing have cells without a point on a pattern fixed by the
    camera rays (the same in every epoch). Left as holes (or mean-filled) that pattern dominates the
    correlation and locks chips at zero motion or rejects them; interpolated, the ground texture does.
    """
    ok = np.isfinite(values)
    if ok.all() or not ok.any():
        return np.asarray(values, dtype=np.float64)
    weight = ndimage.gaussian_filter(ok.astype(np.float64), sigma_cells, mode="constant")
    total = ndimage.gaussian_filter(np.where(ok, values, 0.0), sigma_cells, mode="constant")
    near = ndimage.distance_transform_edt(~ok) <= max_gap_cells
    with np.errstate(invalid="ignore", divide="ignore"):
        smooth = total / weight
    fill = ~ok & near & (weight > 1e-3)
    return np.asarray(np.where(ok, values, np.where(fill, smooth, np.nan)), dtype=np.float64)


def hillshade(height: FloatArray, cell_m: float, azimuth_deg: float = 315.0, altitude_deg: float = 45.0,
              ) -> FloatArray:
    """Shaded relief in [0, 1] of a height grid (NaN stays NaN)."""
    gy, gx = np.gradient(height, cell_m)
    slope = np.arctan(np.hypot(gx, gy))
    aspect = np.arctan2(-gx, gy)
    az, alt = math.radians(azimuth_deg), math.radians(altitude_deg)
    shade = math.sin(alt) * np.cos(slope) + math.cos(alt) * np.sin(slope) * np.cos(az - aspect)
    return np.asarray(np.clip(shade, 0.0, 1.0), dtype=np.float64)


@dataclass(frozen=True)
class AreaChips:
    """The chips of one area matching: grey images, the chip centres to try, their tests, the search radius."""

    earlier: EpochGrid
    later: EpochGrid
    params: AreaCorrelationParams
    i1: NDArray[np.float32]
    i2: NDArray[np.float32]
    rows: NDArray[np.int64]  # chip centres inside the region, on the grid of spacing_px
    cols: NDArray[np.int64]
    enough: NDArray[np.bool_]  # enough valid cells
    flat: NDArray[np.bool_]  # min = max over the chip (then numpy's std decides)
    search_px: int
    cell_m: float

    def parts(self, n: int) -> list[slice]:
        """n consecutive parts of the chips (area_match of each, area_vectors of all: area_correlation)."""
        bounds = np.linspace(0, len(self.rows), max(1, n) + 1).astype(int)
        return [slice(int(a), int(b)) for a, b in itertools.pairwise(bounds)]


@dataclass(frozen=True)
class AreaMatches:
    """The accepted chips of a part: start cell, sub-pixel end, height change, correlation peak."""

    r1: NDArray[np.int64]
    c1: NDArray[np.int64]
    c2: FloatArray
    r2: FloatArray
    dz: FloatArray
    quality: FloatArray


def area_chips(earlier: EpochGrid, later: EpochGrid, region: BoolArray | None,
               params: AreaCorrelationParams | None = None) -> AreaChips:
    """The chips area_correlation tries: on a grid inside region (all cells if None), with their tests."""
    p = params or AreaCorrelationParams()
    px = min(earlier.geometry.pixel_size_m())
    if p.source == "shaded":
        img1, img2 = hillshade(earlier.height, px), hillshade(later.height, px)
    elif p.source == "ortho":
        img1, img2 = earlier.ortho, later.ortho
    else:
        raise ValueError(f"unknown source {p.source!r}")
    fill1 = float(np.nanmean(img1)) if np.isfinite(img1).any() else 0.0
    fill2 = float(np.nanmean(img2)) if np.isfinite(img2).any() else 0.0
    i1 = np.where(np.isfinite(img1), img1, fill1).astype(np.float32)
    i2 = np.where(np.isfinite(img2), img2, fill2).astype(np.float32)
    hw = p.chip_half_px
    s = math.ceil(p.max_displacement_m / px) + 1
    h, w = i1.shape
    b = hw + s + 1
    rows, cols = np.mgrid[b : h - b : p.spacing_px, b : w - b : p.spacing_px]
    rows, cols = rows.ravel(), cols.ravel()
    keep = np.isfinite(earlier.height[rows, cols]) & np.isfinite(img1[rows, cols])
    if region is not None:
        keep &= region[rows, cols]
    rows, cols = rows[keep], cols[keep]
    # holes are filled with the mean; a chip that is mostly holes has no texture to match. Both tests for all
    # chips at once: the valid cells counted by a box sum, flat chips found by their min = max (those few get
    # numpy's std, so the test is the one-by-one test exactly)
    size = (2 * hw + 1, 2 * hw + 1)
    n_valid = cv2.boxFilter(np.isfinite(img1).astype(np.float32), -1, size, normalize=False,
                            borderType=cv2.BORDER_CONSTANT)[rows, cols]
    enough = n_valid / float(size[0] * size[1]) >= p.min_valid
    kernel = np.ones(size, np.uint8)
    flat = (cv2.dilate(i1, kernel) == cv2.erode(i1, kernel))[rows, cols]
    return AreaChips(earlier, later, p, i1, i2, rows.astype(np.int64), cols.astype(np.int64), enough, flat, s, px)


def area_match(chips: AreaChips, part: slice | None = None) -> AreaMatches:
    """NCC peak, sub-pixel end and height change of the chips in part (all if None); independent per chip."""
    p, i1, i2, s = chips.params, chips.i1, chips.i2, chips.search_px
    hw = p.chip_half_px
    sel = slice(None) if part is None else part
    # per chip only what needs its own window (NCC and its peak); the sub-pixel refinement and the heights
    # then run for all accepted chips at once (refine_translations, patch_height_changes: the same rules)
    at_r, at_c, peak_c, peak_r, quality = [], [], [], [], []
    for r, c, ok, level in zip(chips.rows[sel].tolist(), chips.cols[sel].tolist(), chips.enough[sel].tolist(),
                               chips.flat[sel].tolist(), strict=True):
        if not ok:
            continue
        chip = i1[r - hw : r + hw + 1, c - hw : c + hw + 1]
        if level and chip.std() <= 0:
            continue
        win = i2[r - hw - s : r + hw + s + 1, c - hw - s : c + hw + s + 1]
        rho = cv2.matchTemplate(win, chip, cv2.TM_CCOEFF_NORMED)
        pr, pc = divmod(int(np.argmax(rho)), rho.shape[1])
        top = float(rho[pr, pc])
        if top < p.min_rho or pr in (0, rho.shape[0] - 1) or pc in (0, rho.shape[1] - 1):
            continue  # weak, or on the window edge (the move may be larger than the search)
        sc, sr = subpixel_peak(rho, pr, pc)  # in float64, as rho's values are exactly
        at_r.append(r)
        at_c.append(c)
        peak_c.append(c + sc - s)
        peak_r.append(r + sr - s)
        quality.append(top)
    r1, c1 = np.asarray(at_r, dtype=np.int64), np.asarray(at_c, dtype=np.int64)
    windows = np.lib.stride_tricks.sliding_window_view(i1, (2 * hw + 1, 2 * hw + 1))[r1 - hw, c1 - hw]
    c2, r2, _ = refine_translations(windows, i2, np.asarray(peak_c, dtype=np.float64),
                                    np.asarray(peak_r, dtype=np.float64))
    dz = patch_height_changes(chips.earlier.height, chips.later.height, c1, r1, c2 - c1, r2 - r1, hw)
    return AreaMatches(r1, c1, c2, r2, dz, np.asarray(quality, dtype=np.float64))


def area_vectors(chips: AreaChips, parts: list[AreaMatches]) -> Vectors:
    """The 2.5D vectors of the matched parts (in chip order), wrong peaks removed by the median test."""
    p, px = chips.params, chips.cell_m
    r1, c1, c2, r2, dz, q = (np.concatenate([getattr(m, k) for m in parts]) if parts else np.zeros(0)
                             for k in ("r1", "c1", "c2", "r2", "dz", "quality"))
    measured = np.isfinite(dz)
    r1, c1, c2, r2, dz, q = (r1[measured].astype(np.int64), c1[measured].astype(np.int64), c2[measured],
                             r2[measured], dz[measured], q[measured])
    z1 = chips.earlier.height[r1, c1].astype(np.float64)
    x1, y1 = plane_xy(chips.earlier.geometry, c1.astype(np.float64), r1.astype(np.float64))
    x2, y2 = plane_xy(chips.later.geometry, c2, r2)
    start = np.column_stack([x1, y1, z1]).reshape(-1, 3)
    end = np.column_stack([x2, y2, z1 + dz]).reshape(-1, 3)
    q = np.asarray(q, dtype=np.float64)
    correlated = len(q)
    if p.median_test is not None:
        keep = median_test(start, end - start, eps_m=p.median_test_eps_cells * px,
                           radius_m=3.0 * p.spacing_px * px, threshold=p.median_test)
        start, end, q = start[keep], end[keep], q[keep]
    return Vectors(start_m=start, end_m=end, quality=q, probability=np.ones(len(q)),
                   residual_m=np.full(len(q), np.nan), method=f"area_ncc_{p.source}_seed001",
                   stats={"chips": float(len(chips.rows)), "correlated": float(correlated), "accepted": float(len(q)),
                          "median_test_rejected": float(correlated - len(q))})


def area_correlation(earlier: EpochGrid, later: EpochGrid, region: BoolArray | None,
                     params: AreaCorrelationParams | None = None) -> Vectors:
    """2.5D vectors from NCC of chips on a grid inside region (all cells if None).

    area_chips, area_match and area_vectors in one call; a caller with threads to spare matches parts of the
    chips side by side (each chip's result does not depend on the others).
    """
    chips = area_chips(earlier, later, region, params)
    return area_vectors(chips, [area_match(chips)])
