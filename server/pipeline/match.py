"""Dense matching of a rectified pair: SGBM in tiles, sub-pixel refinement, filters, confidence, infill.

Convention (Middlebury): a left-image disparity d means left pixel (x, y) matches right pixel (x - d, y).
Invalid disparities are NaN inside the pipeline (the PFM writer turns them into +inf).

Steps for one pair (seed 002 sect. 4 step 4-5, DESIGN.md pipeline step 4):
1. OpenCV SGBM per tile: the full range, or the band predicted from a reference surface or a coarser
   pyramid level (predicted disparity +- margin), searched either as a residual on a right image resampled
   at x - predicted (band_mode "warp", one narrow range everywhere) or per tile with its own range
   (band_mode "tiles"), so that a narrow band costs little.
   Tiles overlap so SGM's path costs see context; memory stays bounded at 21 MP.
2. The same on the horizontally flipped pair gives the right-image disparity; the left-right check keeps
   pixels whose two disparities agree within lr_tolerance_px.
3. The disparity-discontinuity filter (seed 002 sect. 4 step 5): a point is compared with its neighbours on
   the grid; if most of them differ by more than a threshold (a sudden jump in depth), it is discarded.
4. Least-squares sub-pixel refinement (subpixel.py) and a per-pixel precision sigma_px; pixels looser than
   max_sigma_px are dropped and the discontinuity test is repeated on the refined values between direct
   neighbours (post_filter_threshold_px); islands of the refined map (regions cut off by steps or holes,
   smaller than segment_min_px) are dropped. Confidence = 1 / (1 + (sigma_px / 0.1)^2).
5. Occlusion test on the final disparities (occluded): pixels whose right-image position a nearer surface
   covers are dropped.
6. Optional infill of holes (occlusions, rejected pixels) by background propagation along the scanline
   (occluded pixels belong to the farther surface, i.e. the smaller disparity), then a median; pixels the
   occlusion test dropped keep their own matched value there instead (still not measured).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from server.pipeline.subpixel import SubpixelParams, refine_disparity_qc

F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]
BoolA = NDArray[np.bool_]


@dataclass(frozen=True)
class MatchParams:
    """Settings of the dense matcher (pixels of the rectified images)."""

    block_size_px: int = 3
    p1_factor: int = 8
    p2_factor: int = 32
    uniqueness_pct: int = 10
    speckle_window_px: int = 100
    speckle_range_px: int = 2
    mode: str = "3way"  # "3way" (bounded memory), "hh" (8 paths, full image), "sgbm" (5 paths)
    tile_px: int = 768
    tile_overlap_px: int = 48
    # issue #29.8: 1.0 px kept pixels that half-failed the check, most next to holes (full-res flank twin: the
    # points beside an unmatched pixel 13 cm RMS along Ze, 45 % of the squared error). 0.5 px: points' height
    # RMS along Ze flank 6.2 -> 5.7 cm for 2.1 % of the points, saxe 4.2 -> 4.1 cm for 1.1 %, the flank DEM
    # 10.2 -> 9.1 cm (surface_twin_x1_flank_lr.md, surface_twin_x1_lr.md); the close-range Motorcycle pair
    # keeps more pixels within 1 px of the truth than plain SGBM (79.7 / 78.4 %) at bad-1 4.7 / 7.9 %
    # (surface_close_range.md)
    lr_tolerance_px: float = 0.5
    discontinuity_step_px: int = 2
    discontinuity_threshold_px: float = 2.0
    discontinuity_min_agree: float = 0.5
    post_filter_threshold_px: float | None = 1.0
    # refined disparities: connected regions (steps <= segment_step_px between neighbours) smaller than
    # segment_min_px are dropped; full-res twin: depth RMS 0.31 -> 0.20 m for 0.9 % of the points
    segment_min_px: int | None = 200
    segment_step_px: float = 1.0
    subpixel: SubpixelParams = field(default_factory=SubpixelParams)
    refine: bool = True
    fill_holes: bool = False
    max_sigma_px: float = 1.0
    band_mode: str = "warp"  # with a prediction: "warp" (residual search) or "tiles" (per-tile ranges)
    occlusion_tolerance_px: float | None = 1.0  # drop pixels a nearer surface hides from the right camera
    # SGBM on grey levels: BGR pairs are converted once (the refinement works on grey anyway). Full-res twin:
    # stage 9.0 -> 7.6 s, same NMAD (3.87 cm) and points (-0.1 %); Middlebury bad-2.0 motorcycle 6.76 vs
    # 6.68 % in colour, cones equal, tsukuba 3.73 vs 4.04 % (match_middlebury.md)
    grey: bool = True


@dataclass(frozen=True)
class MatchQC:
    """Quality numbers of one matching run (fractions of the left image's pixels)."""

    pixels: int
    raw_valid_fraction: float
    lr_rejected_fraction: float
    discontinuity_rejected_fraction: float
    band_rejected_fraction: float
    measured_fraction: float
    filled_fraction: float
    median_sigma_px: float
    tiles: int
    disparity_evaluations: int
    occlusion_rejected_fraction: float = 0.0
    lsm_iterations: int = 0  # the sub-pixel refinement's largest iteration count over its chunks
    lsm_final_step_px: float = 0.0  # its largest last step (subpixel.STEP_QUANTILE of a chunk's pixels)
    lsm_converged_fraction: float = 1.0  # chunks that converged before max_iterations

    def as_dict(self) -> dict[str, float | int]:
        """JSON-ready numbers."""
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)  # type: ignore[misc]
                for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class Disparity:
    """A left-image disparity map with its precision and confidence."""

    disparity_px: F32  # NaN = invalid; filled pixels are finite but measured is False
    sigma_px: F32  # a-posteriori matching precision (NaN where not measured)
    confidence: F32  # 0..1; 0 where not measured
    measured: BoolA
    qc: MatchQC


_MODES = {"3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY, "hh": cv2.STEREO_SGBM_MODE_HH,
          "sgbm": cv2.STEREO_SGBM_MODE_SGBM}


def _sgbm(left: U8, right: U8, d_min: int, n_disp: int, p: MatchParams) -> F32:
    """SGBM on one (padded) window; NaN where SGBM gives no disparity."""
    cn = 1 if left.ndim == 2 else left.shape[2]
    bs = p.block_size_px
    matcher = cv2.StereoSGBM.create(
        minDisparity=d_min, numDisparities=n_disp, blockSize=bs,
        P1=p.p1_factor * cn * bs * bs, P2=p.p2_factor * cn * bs * bs, disp12MaxDiff=-1,
        uniquenessRatio=p.uniqueness_pct, speckleWindowSize=p.speckle_window_px,
        speckleRange=p.speckle_range_px, mode=_MODES[p.mode],
    )
    raw = np.asarray(matcher.compute(left, right), np.int16)
    out = raw.astype(np.float32) / 16.0
    out[raw <= (d_min - 1) * 16] = np.nan
    return out


def _pad_cols(img: U8, x0: int, x1: int) -> U8:
    """Columns x0..x1 of img (may lie outside), replicating the border."""
    w = img.shape[1]
    lo, hi = max(x0, 0), min(x1, w)
    core = img[:, lo:hi]
    return np.asarray(cv2.copyMakeBorder(core, 0, 0, lo - x0, x1 - hi, cv2.BORDER_REPLICATE), np.uint8)


def _tile_disparity(left: U8, right: U8, y0: int, y1: int, x0: int, x1: int,
                    d_lo: int, d_hi: int, p: MatchParams) -> F32:
    """SGBM disparity of left[y0:y1, x0:x1] searching d in [d_lo, d_hi]."""
    n_disp = max(16, math.ceil((d_hi - d_lo + 1) / 16.0) * 16)
    d_max = d_lo + n_disp - 1
    pad_l = max(d_max, 0) + p.block_size_px
    pad_r = max(-d_lo, 0) + p.block_size_px
    lw = _pad_cols(left[y0:y1], x0 - pad_l, x1 + pad_r)
    rw = _pad_cols(right[y0:y1], x0 - pad_l, x1 + pad_r)
    d = _sgbm(lw, rw, d_lo, n_disp, p)
    return d[:, pad_l:pad_l + (x1 - x0)]


def _tiles(size: int, tile: int) -> list[tuple[int, int]]:
    n = max(1, math.ceil(size / tile))
    edges = [round(i * size / n) for i in range(n + 1)]
    return list(itertools.pairwise(edges))


def sgbm_tiled(left: U8, right: U8, band_lo: F32, band_hi: F32, p: MatchParams) -> tuple[F32, int, int]:
    """Left-image SGBM disparity in tiles; each tile searches the union of its pixels' bands.

    Returns (disparity with NaN holes and pixels outside their band removed, tiles, disparity evaluations).
    """
    h, w = left.shape[:2]
    out = np.full((h, w), np.nan, np.float32)
    ov = p.tile_overlap_px
    n_tiles = 0
    evaluations = 0
    for ty0, ty1 in _tiles(h, p.tile_px):
        for tx0, tx1 in _tiles(w, p.tile_px):
            lo = band_lo[ty0:ty1, tx0:tx1]
            hi = band_hi[ty0:ty1, tx0:tx1]
            finite = np.isfinite(lo) & np.isfinite(hi)
            if not finite.any():
                continue
            d_lo = math.floor(float(lo[finite].min()))
            d_hi = math.ceil(float(hi[finite].max()))
            y0, y1 = max(ty0 - ov, 0), min(ty1 + ov, h)
            x0, x1 = max(tx0 - ov, 0), min(tx1 + ov, w)
            d = _tile_disparity(left, right, y0, y1, x0, x1, d_lo, d_hi, p)
            out[ty0:ty1, tx0:tx1] = d[ty0 - y0:ty1 - y0, tx0 - x0:tx1 - x0]
            n_tiles += 1
            evaluations += (y1 - y0) * (x1 - x0) * max(16, math.ceil((d_hi - d_lo + 1) / 16) * 16)
    return out, n_tiles, evaluations


def right_band(band_lo: F32, band_hi: F32) -> tuple[F32, F32]:
    """The disparity band of right-image pixels from the left-image band (forward-warped, widened)."""
    finite = np.isfinite(band_lo) & np.isfinite(band_hi)
    if finite.all():
        lo_v, hi_v = float(band_lo.min()), float(band_hi.max())
        if lo_v == float(band_lo.max()) and hi_v == float(band_hi.min()):
            return band_lo.copy(), band_hi.copy()
    h, w = band_lo.shape
    rows, cols = np.nonzero(finite)
    mid = 0.5 * (band_lo[rows, cols] + band_hi[rows, cols])
    xr = np.round(cols - mid).astype(np.int64)
    inside = (xr >= 0) & (xr < w)
    lo_r = np.full((h, w), 1e9, np.float32)
    hi_r = np.full((h, w), -1e9, np.float32)
    lo_r[rows[inside], xr[inside]] = band_lo[rows[inside], cols[inside]]
    hi_r[rows[inside], xr[inside]] = band_hi[rows[inside], cols[inside]]
    # widen so that pixels the warp skipped (occlusions, depth steps) still get a band
    k = np.ones((7, 15), np.uint8)
    lo_s = np.asarray(cv2.erode(lo_r, k), np.float32)
    hi_s = np.asarray(cv2.dilate(hi_r, k), np.float32)
    lo_out = np.where(lo_s < 1e8, lo_s, np.nan).astype(np.float32)
    hi_out = np.where(hi_s > -1e8, hi_s, np.nan).astype(np.float32)
    return lo_out, hi_out


def lr_check(d_left: F32, d_right: F32, tolerance_px: float) -> BoolA:
    """Pixels of the left disparity confirmed by the right-image disparity at x - d."""
    h, w = d_left.shape
    xr = np.arange(w, dtype=np.float32)[None, :] - d_left
    xi = np.rint(np.nan_to_num(xr, nan=-1.0)).astype(np.int64)
    inside = (xi >= 0) & (xi < w) & np.isfinite(d_left)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    back = np.full((h, w), np.nan, np.float32)
    back[inside] = d_right[rows[inside], xi[inside]]
    with np.errstate(invalid="ignore"):
        ok: BoolA = np.abs(d_left - back) <= tolerance_px
    return ok


def discontinuity_filter(d: F32, step_px: int, threshold_px: float, min_agree: float) -> BoolA:
    """Seed 002 sect. 4 step 5: keep points that agree (|d - d_n| <= threshold) with most valid neighbours.

    The neighbours are the 8 grid points at distance step_px; a point with no valid neighbour is an isolated
    match and is discarded too. OpenCV does the per-neighbour work (invalid points carry a far sentinel
    value, so they never agree with a valid one).
    """
    h, w = d.shape
    s = step_px
    finite = np.isfinite(d)
    vals = np.array(d, np.float32)
    cv2.patchNaNs(vals, -1e9)
    pad = cv2.copyMakeBorder(vals, s, s, s, s, cv2.BORDER_CONSTANT, value=-1e9)
    ring = np.ones((3, 3), np.float32)
    ring[1, 1] = 0.0
    kernel = np.zeros((2 * s + 1, 2 * s + 1), np.float32)
    kernel[::s, ::s] = ring
    valid_n = cv2.filter2D(finite.view(np.uint8), -1, kernel, borderType=cv2.BORDER_CONSTANT)  # 0..8
    agree = np.zeros((h, w), np.uint8)
    for dy in (-s, 0, s):
        for dx in (-s, 0, s):
            if dy == 0 and dx == 0:
                continue
            diff = cv2.absdiff(pad[s + dy:s + dy + h, s + dx:s + dx + w], vals)
            close = cv2.compare(diff, float(threshold_px), cv2.CMP_LE)  # type: ignore[call-overload]  # a scalar
            cv2.add(agree, 1, dst=agree, mask=close)
    # agree (an integer) >= min_agree * max(valid_n, 1)  <=>  agree >= ceil(...): one table lookup
    need = np.ceil(min_agree * np.maximum(np.arange(256), 1))
    keep: BoolA = finite & (valid_n > 0) & (agree >= cv2.LUT(valid_n, np.clip(need, 0, 255).astype(np.uint8)))
    return keep


def small_segments(d: F32, min_px: int, step_px: float) -> BoolA:
    """Valid pixels in connected regions (4-neighbours within step_px) of fewer than min_px pixels.

    Islands of a consistent but wrong disparity survive the neighbour tests (their inside agrees with
    itself); they are small and cut off from the surface around them by steps or holes (OpenCV's speckle
    filter on the refined values, in 1/8 px). Full-res twin: 82 % of the island pixels border holes only,
    and their median depth error is 0.20 m against 2.6 cm for the points kept.
    """
    finite = np.isfinite(d)
    if not finite.any():
        return np.zeros(d.shape, bool)
    base = float(np.min(d[finite]))
    span = float(np.max(d[finite])) - base
    scale = min(8.0, 32000.0 / max(span, 1e-6))  # int16 steps: 1/8 px unless the range is very wide
    q = np.where(finite, np.round((d - base) * scale) + 1.0, 0.0).astype(np.int16)
    cv2.filterSpeckles(q, 0, min_px, max(1, round(step_px * scale)))
    small: BoolA = finite & (q == 0)
    return small


def occluded(d: F32, tolerance_px: float) -> BoolA:
    """Pixels hidden from the right camera by a nearer surface: a pixel further right lands left of them.

    A left pixel x lands at x - d(x) in the right image; on an unfolded surface that increases along the
    row. Where some pixel x' > x lands more than tolerance_px left of x - d(x), the nearer surface at x'
    covers x's right-image position, and x's match is a guess (the left-right check in the residual domain
    does not see this: the resampled right image has the fold already in it).
    """
    h, w = d.shape
    xr = np.arange(w, dtype=np.float32)[None, :] - d
    landed = np.isfinite(xr)
    rev = np.minimum.accumulate(np.where(landed, xr, np.inf)[:, ::-1], axis=1)[:, ::-1]
    right_min = np.concatenate([rev[:, 1:], np.full((h, 1), np.inf, np.float32)], axis=1)
    with np.errstate(invalid="ignore"):
        hidden: BoolA = landed & (right_min < xr - tolerance_px)
    return hidden


def _fill_rows(d: F32, between: Callable[[F32, F32, F32], F32]) -> F32:
    """Fill NaN runs along each row from the values at the run's two ends (lv, rv: NaN where the run meets
    the border) and the position t (0 .. 1) in the run; rows without any value from the columns the same way."""
    h, w = d.shape
    valid = np.isfinite(d)
    if valid.all() or not valid.any():
        return np.array(d, np.float32)
    idx = np.broadcast_to(np.arange(w)[None, :], (h, w))
    left_i = np.maximum.accumulate(np.where(valid, idx, -1), axis=1)
    right_i = np.minimum.accumulate(np.where(valid, idx, w)[:, ::-1], axis=1)[:, ::-1]
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    lv = np.where(left_i >= 0, d[rows, np.clip(left_i, 0, w - 1)], np.nan).astype(np.float32)
    rv = np.where(right_i < w, d[rows, np.clip(right_i, 0, w - 1)], np.nan).astype(np.float32)
    t = ((idx - left_i) / np.maximum(right_i - left_i, 1)).astype(np.float32)
    with np.errstate(invalid="ignore"):
        fill = between(lv, rv, t)
    out = np.where(valid, d, fill).astype(np.float32)
    if np.isnan(out).any():  # rows without any value
        out = np.where(np.isnan(out), _fill_rows(np.ascontiguousarray(out.T), between).T, out).astype(np.float32)
    return out


def fill_background(d: F32) -> F32:
    """Fill NaN runs along each row with the smaller (farther) of the disparities at the run's two ends."""
    return _fill_rows(d, lambda lv, rv, t: np.fmin(lv, rv))


def _interpolate(lv: F32, rv: F32, t: F32) -> F32:
    """Linear between the two ends; a run at the border takes its one end's value."""
    inner = lv + t * (rv - lv)
    return np.where(np.isfinite(inner), inner, np.fmax(lv, rv)).astype(np.float32)


def fill_rows_linear(d: F32) -> F32:
    """Fill NaN runs along each row by linear interpolation between the run's two ends, so that a plane
    stays a plane whichever way its disparity runs (a run at the border takes its one end's value); rows
    without any value are filled the same way along the columns. Valid values are kept."""
    return _fill_rows(d, _interpolate)


def _grey_u8(img: U8) -> U8:
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), np.uint8) if img.ndim == 3 else img


def _gray(img: U8) -> F32:
    return np.asarray(_grey_u8(img), np.float32)


def _lr_pass(left: U8, right: U8, lo: F32, hi: F32, lo_r: F32, hi_r: F32,
             p: MatchParams) -> tuple[F32, BoolA, BoolA, BoolA, int, int]:
    """Left SGBM in band, right SGBM (flipped pair), left-right check: (d, raw valid, band rej., lr rej., ...)."""
    d_left, n_tiles, evals = sgbm_tiled(left, right, lo, hi, p)
    raw_valid = np.isfinite(d_left)
    with np.errstate(invalid="ignore"):
        in_band = (d_left >= lo - 1.0) & (d_left <= hi + 1.0)
    band_rejected = raw_valid & ~in_band
    d_left[band_rejected] = np.nan
    d_r_flipped, n_r, evals_r = sgbm_tiled(np.ascontiguousarray(right[:, ::-1]),
                                           np.ascontiguousarray(left[:, ::-1]),
                                           np.ascontiguousarray(lo_r[:, ::-1]),
                                           np.ascontiguousarray(hi_r[:, ::-1]), p)
    d_right = np.ascontiguousarray(d_r_flipped[:, ::-1])
    lr_ok = lr_check(d_left, d_right, p.lr_tolerance_px)
    lr_rejected = np.isfinite(d_left) & ~lr_ok
    d = np.where(lr_ok, d_left, np.nan).astype(np.float32)
    return d, raw_valid, band_rejected, lr_rejected, n_tiles + n_r, evals + evals_r


def _only_roi(band: F32, roi: BoolA | None) -> F32:
    """The band with no range (NaN) outside the pixels of interest: tiles without any are not matched."""
    return band if roi is None else np.where(roi, band, np.nan).astype(np.float32)


def _match_banded(left: U8, right: U8, predicted_px: F32 | None, d_min: float, d_max: float, margin_px: float,
                  p: MatchParams, roi: BoolA | None = None) -> tuple[F32, BoolA, BoolA, BoolA, int, int]:
    """Direct search: every tile searches the union of its pixels' bands (the full range without a prediction)."""
    h, w = left.shape[:2]
    if predicted_px is None:
        lo = np.full((h, w), d_min, np.float32)
        hi = np.full((h, w), d_max, np.float32)
    else:
        has = np.isfinite(predicted_px)
        lo = np.where(has, np.maximum(predicted_px - margin_px, d_min), d_min).astype(np.float32)
        hi = np.where(has, np.minimum(predicted_px + margin_px, d_max), d_max).astype(np.float32)
    lo, hi = _only_roi(lo, roi), _only_roi(hi, roi)
    lo_r, hi_r = right_band(lo, hi)  # where the pixels of interest land in the right image, and their bands
    return _lr_pass(left, right, lo, hi, lo_r, hi_r, p)


def _match_residual(left: U8, right: U8, predicted_px: F32, d_min: float, d_max: float, margin_px: float,
                    p: MatchParams, roi: BoolA | None = None,
                    col0: int = 0) -> tuple[F32, BoolA, BoolA, BoolA, int, int]:
    """Guided search in the residual domain: the right image is first resampled at x - predicted(x, y), so
    that SGBM searches only the residual r in [-margin, margin] everywhere (one narrow constant range, however
    much the prediction varies across a tile); d = predicted + r. Unknown predictions are filled from the
    nearest known ones along the row (the farther side). left may be a window of columns starting at the
    right image's column col0."""
    h, w = left.shape[:2]
    pred = np.clip(fill_background(np.asarray(predicted_px, np.float32)), d_min, d_max).astype(np.float32)
    xs = np.arange(col0, col0 + w, dtype=np.float32)[None, :] - pred
    ys = np.ascontiguousarray(np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)))
    warped = np.asarray(cv2.remap(right, np.ascontiguousarray(xs), ys, cv2.INTER_CUBIC,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=0), np.uint8)
    m = float(math.ceil(margin_px))
    band = np.full((h, w), m, np.float32)
    if roi is not None:  # the warped right image is aligned with the left one: the same pixels, +- the margin
        reach = 2 * int(m) + 3
        band_r = _only_roi(band, cv2.dilate(roi.astype(np.uint8), np.ones((1, reach), np.uint8)) > 0)
        band = _only_roi(band, roi)
    else:
        band_r = band
    r, raw_valid, band_rejected, lr_rejected, tiles, evals = _lr_pass(left, warped, -band, band, -band_r, band_r,
                                                                      p)
    return (pred + r).astype(np.float32), raw_valid, band_rejected, lr_rejected, tiles, evals


def match_pair(left: U8, right: U8, d_min: float, d_max: float, params: MatchParams = MatchParams(),
               predicted_px: F32 | None = None, margin_px: float = 8.0, roi: BoolA | None = None) -> Disparity:
    """Dense left-image disparity of a rectified pair (uint8 grey or BGR images of the same size).

    Without predicted_px the search range is [d_min, d_max] everywhere. With predicted_px (a disparity
    predicted from a reference surface or a coarse pass, NaN where unknown) each pixel searches
    predicted +- margin_px, clipped to [d_min, d_max]: in band_mode "warp" through a resampled right image
    (unknown predictions filled from their neighbours), in "tiles" per tile (pixels without a prediction
    search the whole range).

    roi (optional) marks the pixels whose disparity is wanted: SGBM tiles and refinement chunks without any
    are skipped and stay NaN, and the QC fractions count roi pixels only. Give it a margin of some pixels
    around the points to keep, for the neighbourhood filters.
    """
    if left.shape != right.shape:
        raise ValueError(f"left {left.shape} and right {right.shape} images differ in size")
    if not d_max > d_min:
        raise ValueError(f"disparity range [{d_min}, {d_max}] is empty")
    h, w = left.shape[:2]
    if predicted_px is not None and predicted_px.shape != (h, w):
        raise ValueError(f"predicted disparity {predicted_px.shape} does not match the image {(h, w)}")
    if roi is not None and roi.shape != (h, w):
        raise ValueError(f"roi {roi.shape} does not match the image {(h, w)}")
    residual = predicted_px is not None and params.band_mode == "warp" and bool(np.isfinite(predicted_px).any())
    if params.grey:
        left, right = _grey_u8(left), _grey_u8(right)
    if roi is None:
        return _match_window(left, right, d_min, d_max, params, predicted_px, margin_px, None, 0, residual)
    rows, cols = np.flatnonzero(roi.any(axis=1)), np.flatnonzero(roi.any(axis=0))
    if rows.size == 0:
        return _nothing_to_match(h, w)
    # the window holding the roi (plus the SGBM tile overlap): rows always; columns in the residual domain,
    # where the right image is resampled into the left one's columns anyway
    halo = params.tile_overlap_px
    r0, r1 = max(0, int(rows[0]) - halo), min(h, int(rows[-1]) + 1 + halo)
    c0, c1 = (max(0, int(cols[0]) - halo), min(w, int(cols[-1]) + 1 + halo)) if residual else (0, w)
    if (r0, r1, c0, c1) == (0, h, 0, w):
        return _match_window(left, right, d_min, d_max, params, predicted_px, margin_px, roi, 0, residual)
    pred = None if predicted_px is None else predicted_px[r0:r1, c0:c1]
    part = _match_window(left[r0:r1, c0:c1], right[r0:r1], d_min, d_max, params, pred, margin_px,
                         roi[r0:r1, c0:c1], c0, residual)
    out = [np.full((h, w), np.nan, np.float32), np.full((h, w), np.nan, np.float32),
           np.zeros((h, w), np.float32), np.zeros((h, w), bool)]
    for full, win in zip(out, (part.disparity_px, part.sigma_px, part.confidence, part.measured), strict=True):
        full[r0:r1, c0:c1] = win
    return Disparity(out[0], out[1], out[2], out[3], part.qc)


def _nothing_to_match(h: int, w: int) -> Disparity:
    """The answer for an empty roi: no disparity anywhere."""
    nan = np.full((h, w), np.nan, np.float32)
    qc = MatchQC(pixels=0, raw_valid_fraction=0.0, lr_rejected_fraction=0.0, discontinuity_rejected_fraction=0.0,
                 band_rejected_fraction=0.0, measured_fraction=0.0, filled_fraction=0.0,
                 median_sigma_px=float("nan"), tiles=0, disparity_evaluations=0)
    return Disparity(nan, nan.copy(), np.zeros((h, w), np.float32), np.zeros((h, w), bool), qc)


def _match_window(left: U8, right: U8, d_min: float, d_max: float, params: MatchParams,
                  predicted_px: F32 | None, margin_px: float, roi: BoolA | None, col0: int,
                  residual: bool) -> Disparity:
    """match_pair on left (a window of columns starting at right's column col0 in the residual domain)."""
    h, w = left.shape[:2]
    if residual:
        assert predicted_px is not None
        d, raw_valid, band_rejected, lr_rejected, n_tiles, evals = _match_residual(
            left, right, predicted_px, d_min, d_max, margin_px, params, roi, col0)
    else:
        d, raw_valid, band_rejected, lr_rejected, n_tiles, evals = _match_banded(
            left, right, predicted_px, d_min, d_max, margin_px, params, roi)
    if roi is not None:
        d[~roi] = np.nan

    keep = discontinuity_filter(d, params.discontinuity_step_px, params.discontinuity_threshold_px,
                                params.discontinuity_min_agree)
    disc_rejected = np.isfinite(d) & ~keep
    d[~keep] = np.nan

    if params.refine:
        d, sigma, refine_qc = refine_disparity_qc(_gray(left), _gray(right), d, params.subpixel, col0)
        too_loose = np.isfinite(d) & ~(sigma <= params.max_sigma_px)
        sigma[too_loose] = np.nan
        d[too_loose] = np.nan
        if params.post_filter_threshold_px is not None:
            # the discontinuity test again on the refined values, between direct neighbours
            keep2 = discontinuity_filter(d, 1, params.post_filter_threshold_px, params.discontinuity_min_agree)
            disc_rejected |= np.isfinite(d) & ~keep2
            d[~keep2] = np.nan
            sigma[~keep2] = np.nan
        if params.segment_min_px is not None:
            small = small_segments(d, params.segment_min_px, params.segment_step_px)
            d[small] = np.nan
            sigma[small] = np.nan
            disc_rejected |= small
    else:
        sigma = np.where(np.isfinite(d), 1.0 / 16.0 / math.sqrt(12.0), np.nan).astype(np.float32)
        refine_qc = None
    matched = d.copy()  # what the matcher found, before the occlusion test
    if params.occlusion_tolerance_px is not None:
        occlusion_rejected = occluded(d, params.occlusion_tolerance_px)
        d[occlusion_rejected] = np.nan
        sigma[occlusion_rejected] = np.nan
    else:
        occlusion_rejected = np.zeros((h, w), bool)
    measured = np.isfinite(d)
    conf = np.where(measured, 1.0 / (1.0 + (np.nan_to_num(sigma, nan=1.0) / 0.1) ** 2), 0.0).astype(np.float32)

    filled_fraction = 0.0
    if params.fill_holes and measured.any():
        # an occluded pixel is not a measurement, but in a filled map it keeps the matcher's own value (and
        # the other holes are filled from it too): SGM's paths carry the background into the occlusion better
        # than the scanline fill (Middlebury bad-2.0 motorcycle 7.56 -> 6.76 %, cones 8.74 -> 8.25 %)
        f = fill_background(np.where(occlusion_rejected, matched, d).astype(np.float32))
        med = np.asarray(cv2.medianBlur(np.nan_to_num(f, nan=0.0).astype(np.float32), 5), np.float32)
        fill = np.where(occlusion_rejected, matched, np.where(np.isfinite(f), med, np.nan))
        d = np.where(measured, d, fill).astype(np.float32)
        filled_fraction = float((np.isfinite(d) & ~measured).mean())
    sel = np.ones((h, w), bool) if roi is None else roi
    n = max(int(sel.sum()), 1)
    qc = MatchQC(
        pixels=n,
        raw_valid_fraction=float(raw_valid[sel].sum() / n),
        lr_rejected_fraction=float(lr_rejected[sel].sum() / n),
        discontinuity_rejected_fraction=float(disc_rejected[sel].sum() / n),
        band_rejected_fraction=float(band_rejected[sel].sum() / n),
        measured_fraction=float(measured[sel].sum() / n),
        filled_fraction=filled_fraction,
        median_sigma_px=float(np.nanmedian(sigma)) if np.isfinite(sigma).any() else float("nan"),
        tiles=n_tiles,
        disparity_evaluations=evals,
        occlusion_rejected_fraction=float(occlusion_rejected[sel].sum() / n),
        lsm_iterations=0 if refine_qc is None else refine_qc.iterations_max,
        lsm_final_step_px=0.0 if refine_qc is None else refine_qc.final_step_px,
        lsm_converged_fraction=1.0 if refine_qc is None else refine_qc.converged_fraction,
    )
    return Disparity(d, sigma.astype(np.float32), conf, measured, qc)


def plain_sgbm(left: U8, right: U8, d_min: int, d_max: int, block_size_px: int = 5) -> F32:
    """Plain full-range OpenCV SGBM with common settings, the benchmark baseline (NaN = invalid)."""
    cn = 1 if left.ndim == 2 else left.shape[2]
    n_disp = max(16, math.ceil((d_max - d_min + 1) / 16) * 16)
    bs = block_size_px
    matcher = cv2.StereoSGBM.create(minDisparity=d_min, numDisparities=n_disp, blockSize=bs,
                                    P1=8 * cn * bs * bs, P2=32 * cn * bs * bs, disp12MaxDiff=1,
                                    uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                    mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    raw = np.asarray(matcher.compute(left, right), np.int16)
    out = raw.astype(np.float32) / 16.0
    out[raw <= (d_min - 1) * 16] = np.nan
    return out
