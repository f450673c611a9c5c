"""Dense matcher: known-answer shifts, sub-pixel refinement, filters, band mode, and real Middlebury Cones."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from server.pipeline.match import (
    MatchParams,
    discontinuity_filter,
    fill_background,
    fill_rows_linear,
    lr_check,
    match_pair,
    occluded,
    plain_sgbm,
    small_segments,
)
from server.pipeline.subpixel import SubpixelParams, refine_disparity, refine_disparity_reference

DATA = Path(__file__).parent.parent / "data" / "middlebury-cones-q"


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    return cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 1.2)


def _pair(true_d: np.ndarray, seed: int = 1, pad: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Right image = texture; left(x) = right(x - d(x)) (Middlebury convention)."""
    h, w = true_d.shape
    base = _texture(np.random.default_rng(seed), h, w + 2 * pad)
    xs = (np.arange(w)[None, :] + pad - true_d).astype(np.float32)
    ys = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)).copy()
    left = cv2.remap(base, xs, ys, cv2.INTER_CUBIC)
    right = base[:, pad:pad + w]
    return np.clip(left, 0, 255).astype(np.uint8), np.clip(right, 0, 255).astype(np.uint8)


def test_subpixel_shift_recovered_better_than_sgbm_sixteenths():
    h, w = 96, 160
    true_d = (6.3 + 0.004 * np.arange(w)[None, :] * np.ones((h, 1))).astype(np.float32)
    left, right = _pair(true_d)
    inner = (slice(12, -12), slice(12, -12))
    refined = match_pair(left, right, 0, 16)
    raw = match_pair(left, right, 0, 16, replace(MatchParams(), refine=False))
    err_refined = np.nanmean(np.abs(refined.disparity_px - true_d)[inner])
    err_raw = np.nanmean(np.abs(raw.disparity_px - true_d)[inner])
    assert np.isfinite(refined.disparity_px[inner]).mean() > 0.95
    assert err_refined < 0.1
    assert err_refined < err_raw
    assert np.nanmedian(refined.sigma_px) < 0.1
    assert refined.confidence[inner].min() >= 0.0 and refined.confidence[inner].max() <= 1.0


def test_fast_refinement_agrees_with_reference_on_constant_shift():
    h, w = 30, 40
    true_d = np.full((h, w), 4.35, np.float32)
    left, right = _pair(true_d, seed=3)
    start = np.full((h, w), 4.0, np.float32)
    p = SubpixelParams(window_px=7)
    fast, _ = refine_disparity(left.astype(np.float32), right.astype(np.float32), start, p)
    ref = refine_disparity_reference(left.astype(np.float32), right.astype(np.float32), start, p)
    inner = (slice(6, -6), slice(6, -6))
    assert np.abs(ref[inner] - true_d[inner]).mean() < 0.03
    assert np.abs(fast[inner] - ref[inner]).mean() < 0.02


def test_lr_check_rejects_inconsistent_pixels():
    d_left = np.full((4, 20), 3.0, np.float32)
    d_right = np.full((4, 20), 3.0, np.float32)
    d_right[1, 7] = 9.0  # left pixel (1, 10) maps to right x = 7
    ok = lr_check(d_left, d_right, 1.0)
    assert not ok[1, 10]
    assert ok[1, 11] and ok[0, 10]
    assert not ok[:, :3].any()  # x - d falls outside the right image


def test_discontinuity_filter_removes_spikes_keeps_steps():
    d = np.full((20, 20), 10.0, np.float32)
    d[:, 10:] = 20.0  # a genuine depth step: each side agrees with its own neighbours
    d[5, 4] = 40.0  # a gross error
    keep = discontinuity_filter(d, step_px=2, threshold_px=2.0, min_agree=0.5)
    assert not keep[5, 4]
    assert keep[:, 11:].mean() > 0.9 and keep[12, 5]


def _discontinuity_reference(d: np.ndarray, step: int, threshold: float, min_agree: float) -> np.ndarray:
    """The filter's rule written out pixel by pixel."""
    h, w = d.shape
    keep = np.zeros((h, w), bool)
    for y in range(h):
        for x in range(w):
            if not np.isfinite(d[y, x]):
                continue
            valid = agree = 0
            for dy in (-step, 0, step):
                for dx in (-step, 0, step):
                    yy, xx = y + dy, x + dx
                    if (dy, dx) == (0, 0) or not (0 <= yy < h and 0 <= xx < w) or not np.isfinite(d[yy, xx]):
                        continue
                    valid += 1
                    agree += abs(float(d[yy, xx]) - float(d[y, x])) <= threshold
            keep[y, x] = valid > 0 and agree >= min_agree * valid
    return keep


def test_discontinuity_filter_follows_its_rule_on_random_maps_with_holes():
    rng = np.random.default_rng(11)
    for step, threshold, min_agree in ((1, 1.0, 0.5), (2, 2.0, 0.5), (3, 0.7, 0.75), (2, 1.5, 1.0 / 3.0)):
        d = rng.normal(0.0, 1.5, (23, 31)).astype(np.float32)
        d[rng.random(d.shape) < 0.3] = np.nan
        np.testing.assert_array_equal(discontinuity_filter(d, step, threshold, min_agree),
                                      _discontinuity_reference(d, step, threshold, min_agree))


def test_small_segments_drops_islands_cut_off_by_steps_and_keeps_surfaces():
    yy, xx = np.mgrid[0:60, 0:80]
    d = (300.0 + 0.2 * xx + 0.1 * yy).astype(np.float32)  # slanted: 0.2 px steps, one region
    d[:, 60:] += 6.0  # a genuine depth step with a large region beyond it
    d[10:20, 10:20] += 3.0  # an island of 100 px, 3 px off its surroundings
    d[40:44, 30:34] = np.nan  # a hole is not an island
    small = small_segments(d, min_px=200, step_px=1.0)
    assert small[10:20, 10:20].all()
    assert small.sum() == 100
    assert not small_segments(d, min_px=50, step_px=1.0).any()  # 100 px >= 50 px: kept
    assert small_segments(d, min_px=200, step_px=4.0).sum() == 0  # a 3 px step joins at 4 px tolerance
    assert not small_segments(np.full((5, 5), np.nan, np.float32), 200, 1.0).any()


def test_matcher_drops_small_free_standing_regions_unless_asked():
    """A 20 x 20 px block standing 6 px in front of a plane: kept without the filter, dropped below 600 px."""
    h, w = 96, 160
    true_d = np.full((h, w), 20.0, np.float32)
    true_d[38:58, 70:90] = 26.0
    left, right = _pair(true_d, seed=7)
    kept = match_pair(left, right, 0, 48, replace(MatchParams(), segment_min_px=None))
    dropped = match_pair(left, right, 0, 48, replace(MatchParams(), segment_min_px=600))
    inner = (slice(42, 54), slice(76, 86))
    assert np.nanmedian(np.abs(kept.disparity_px[inner] - 26.0)) < 0.3 and kept.measured[inner].mean() > 0.5
    assert not dropped.measured[inner].any()
    assert dropped.qc.discontinuity_rejected_fraction > kept.qc.discontinuity_rejected_fraction
    plane = (slice(10, 30), slice(20, 60))
    np.testing.assert_array_equal(dropped.disparity_px[plane], kept.disparity_px[plane])


def test_fill_background_takes_farther_side():
    row = np.array([[5.0, 5.0, np.nan, np.nan, 9.0, 9.0]], np.float32)
    np.testing.assert_array_equal(fill_background(row), [[5, 5, 5, 5, 9, 9]])


def test_fill_rows_linear_keeps_a_plane_a_plane_and_keeps_the_values():
    yy, xx = np.mgrid[0:60, 0:90]
    for plane in ((30.0 + 0.2 * xx + 0.05 * yy), (30.0 + 0.3 * yy)):  # disparity along the rows, across them
        plane = plane.astype(np.float32)
        d = plane.copy()
        d[20:40, 30:60] = np.nan  # 30 px across
        d[:, 85:] = np.nan  # runs that reach the border take their one end's value
        filled = fill_rows_linear(d)
        known = np.isfinite(d)
        np.testing.assert_array_equal(filled[known], d[known])
        np.testing.assert_allclose(filled[20:40, 30:60], plane[20:40, 30:60], atol=1e-4)
        np.testing.assert_array_equal(filled[:, 85:], np.repeat(d[:, 84:85], 5, axis=1))
    d = np.full((6, 8), np.nan, np.float32)
    d[1, 2], d[4, 2] = 5.0, 8.0  # rows without values: filled along the columns
    np.testing.assert_allclose(fill_rows_linear(d)[2:4, 2], [6.0, 7.0])
    assert np.isfinite(fill_rows_linear(d)).all()
    assert np.isnan(fill_rows_linear(np.full((4, 4), np.nan, np.float32))).all()


@pytest.mark.parametrize("mode", ["warp", "tiles"])
def test_band_mode_matches_full_range_with_fewer_evaluations(mode):
    h, w = 80, 200
    yy, xx = np.mgrid[0:h, 0:w]
    true_d = (40.0 + 0.05 * xx + 0.03 * yy).astype(np.float32)
    left, right = _pair(true_d, seed=5, pad=80)
    params = replace(MatchParams(), tile_px=64, tile_overlap_px=16, band_mode=mode)
    full = match_pair(left, right, 0, 80, params)
    predicted = true_d + 1.5 + 0.5 * np.sin(xx / 17.0).astype(np.float32)
    predicted[:5, :5] = np.nan  # unknown predictions are allowed
    band = match_pair(left, right, 0, 80, params, predicted_px=predicted, margin_px=6.0)
    inner = (slice(10, -10), slice(90, -10))
    assert np.nanmean(np.abs(band.disparity_px - true_d)[inner]) < 0.15
    assert np.isfinite(band.disparity_px[inner]).mean() > 0.9
    assert band.qc.disparity_evaluations * 2 < full.qc.disparity_evaluations


@pytest.mark.parametrize("mode", ["warp", "tiles"])
@pytest.mark.parametrize("cols", [(40, 150), (0, 160)])  # inside; against the left edge (a window at column 0)
def test_roi_skips_tiles_outside_and_keeps_the_answer_inside(mode, cols):
    """Pixels of interest in one corner: fewer SGBM evaluations, the same disparities there, NaN elsewhere."""
    h, w = 192, 384
    yy, xx = np.mgrid[0:h, 0:w]
    true_d = (30.0 + 0.03 * xx + 0.02 * yy).astype(np.float32)
    left, right = _pair(true_d, seed=7, pad=80)
    params = replace(MatchParams(), tile_px=64, tile_overlap_px=16, band_mode=mode)
    predicted = (true_d + 1.0).astype(np.float32)
    roi = np.zeros((h, w), bool)
    roi[20:90, cols[0]:cols[1]] = True
    whole = match_pair(left, right, 0, 64, params, predicted_px=predicted, margin_px=6.0)
    part = match_pair(left, right, 0, 64, params, predicted_px=predicted, margin_px=6.0, roi=roi)
    assert part.qc.disparity_evaluations * 2 < whole.qc.disparity_evaluations
    assert not np.isfinite(part.disparity_px[~roi]).any()
    inner = np.zeros_like(roi)
    inner[30:80, 50:cols[1] - 10] = True  # away from the roi's edge, where the neighbourhood filters see the same
    a, b = whole.disparity_px[inner], part.disparity_px[inner]
    assert np.isfinite(b).mean() > 0.9
    both = np.isfinite(a) & np.isfinite(b)
    # within 0.02 px: the roi's window starts the SGBM tiles and refinement chunks at other pixels, and the
    # refinement is coupled through each window's neighbours (with the pre-filter one pixel in 4500 moves
    # 0.0145 px, nearer the truth); each chunk iterates until its own step falls below the tolerance, so
    # chunks holding other pixels stop at other counts, within about the tolerance of each other
    assert both.mean() > 0.9 and np.abs(a[both] - b[both]).max() < 2e-2
    assert np.mean(np.abs(a[both] - b[both]) < SubpixelParams().step_tol_px) > 0.99
    assert np.nanmean(np.abs(b - true_d[inner])) < 0.15
    with pytest.raises(ValueError, match="roi"):
        match_pair(left, right, 0, 64, params, roi=roi[:10])


def test_bad_input_is_refused():
    img = np.zeros((10, 20), np.uint8)
    with pytest.raises(ValueError, match="differ in size"):
        match_pair(img, np.zeros((10, 21), np.uint8), 0, 16)
    with pytest.raises(ValueError, match="empty"):
        match_pair(img, img, 5, 5)


@pytest.fixture(scope="module")
def cones() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    left = cv2.imread(str(DATA / "left.png"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(DATA / "right.png"), cv2.IMREAD_GRAYSCALE)
    gt = cv2.imread(str(DATA / "disp_left_x4.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 4.0
    gt[gt == 0] = np.nan
    return left, right, gt


def test_cones_bad2_over_all_pixels_beats_plain_sgbm(cones):
    left, right, gt = cones
    valid = np.isfinite(gt)

    def bad2_all(d: np.ndarray) -> float:
        err = np.where(np.isfinite(d), np.abs(d - gt), np.inf)
        return float((err[valid] > 2.0).mean())

    ours = match_pair(left, right, 0, 64, replace(MatchParams(), fill_holes=True))
    plain = plain_sgbm(left, right, 0, 63)
    assert np.isfinite(ours.disparity_px).all()
    assert bad2_all(ours.disparity_px) < 0.10
    assert bad2_all(ours.disparity_px) < 0.7 * bad2_all(plain)
    measured = np.where(ours.measured, ours.disparity_px, np.nan)
    ok = np.isfinite(measured) & valid
    assert np.abs(measured - gt)[ok].mean() < 0.6


def test_occluded_marks_the_background_a_nearer_block_hides_from_the_right_camera():
    """Background at d = 10 with a block at d = 20 on x 50..59: background x 42..49 lands under the block."""
    d = np.full((3, 100), 10.0, np.float32)
    d[:, 50:60] = 20.0
    d[2, 45] = np.nan  # no disparity: never called hidden
    hidden = occluded(d, tolerance_px=1.0)
    expected = np.zeros_like(hidden)
    expected[:, 42:50] = True  # x 40, 41 land at 30, 31: within 1 px of the block's first right pixel (30)
    expected[2, 45] = False
    assert np.array_equal(hidden, expected)
    assert not occluded(np.full((2, 50), 7.0, np.float32), 1.0).any()  # an unfolded surface hides nothing


def test_filled_maps_keep_the_matchers_own_value_where_the_occlusion_test_drops_a_pixel(monkeypatch):
    import server.pipeline.match as match_module

    h, w = 48, 120
    true_d = np.where((np.arange(w)[None, :] >= 60) & (np.arange(w)[None, :] < 80), 14.0, 8.0) * np.ones((h, 1))
    left, right = _pair(true_d.astype(np.float32), seed=6)
    own = match_pair(left, right, 0, 24, replace(MatchParams(), occlusion_tolerance_px=None))
    flagged = np.zeros((h, w), bool)
    flagged[10:30, 30:40] = True  # stands in for pixels a nearer surface hides
    monkeypatch.setattr(match_module, "occluded", lambda d, tol: flagged & np.isfinite(d))
    dropped = match_pair(left, right, 0, 24)
    filled = match_pair(left, right, 0, 24, replace(MatchParams(), fill_holes=True))
    hit = flagged & np.isfinite(own.disparity_px)
    assert hit.sum() > 150
    assert np.isnan(dropped.disparity_px[hit]).all() and not dropped.measured[hit].any()
    np.testing.assert_array_equal(filled.disparity_px[hit], own.disparity_px[hit])
    assert not filled.measured[hit].any() and (filled.confidence[hit] == 0).all()
    assert filled.qc.occlusion_rejected_fraction == pytest.approx(hit.sum() / (h * w))


def test_windows_beside_a_depth_step_measure_the_pixels_next_to_it():
    """A step from 20 to 26 px: the centred 7 px window straddles it; the side windows do not."""
    h, w = 64, 160
    true_d = np.where(np.arange(w)[None, :] < 80, 20.0, 26.0) * np.ones((h, 1))
    left, right = _pair(true_d.astype(np.float32), seed=4)
    start = (true_d + 0.3).astype(np.float32)
    lf, rf = left.astype(np.float32), right.astype(np.float32)
    centred, _ = refine_disparity(lf, rf, start, SubpixelParams(shifted_windows=False))
    adaptive, sigma = refine_disparity(lf, rf, start, SubpixelParams())
    rows, edge, far = slice(8, -8), slice(77, 83), slice(30, 60)
    err_c = np.abs(centred - true_d)[rows, edge]
    err_a = np.abs(adaptive - true_d)[rows, edge]
    assert np.nanmedian(err_a) < 0.5 * np.nanmedian(err_c)
    assert np.nanmedian(np.abs(adaptive - true_d)[rows, far]) < 0.05  # away from the step: unchanged quality
    assert np.isfinite(sigma[rows, edge]).mean() > 0.9


def test_colour_pairs_are_matched_on_their_grey_levels_unless_asked():
    h, w = 64, 120
    true_d = np.full((h, w), 7.4, np.float32)
    grey_l, grey_r = _pair(true_d, seed=5)
    # colour pair whose channels differ: grey conversion must happen once, before SGBM
    tint = np.array([0.6, 1.0, 1.3], np.float32)
    colour = [np.clip(g[..., None].astype(np.float32) * tint, 0, 255).astype(np.uint8) for g in (grey_l, grey_r)]
    as_grey = [cv2.cvtColor(c, cv2.COLOR_BGR2GRAY) for c in colour]
    ours = match_pair(colour[0], colour[1], 0, 16)
    direct = match_pair(as_grey[0], as_grey[1], 0, 16)
    np.testing.assert_array_equal(ours.disparity_px, direct.disparity_px)
    in_colour = match_pair(colour[0], colour[1], 0, 16, replace(MatchParams(), grey=False))
    inner = (slice(12, -12), slice(20, -12))
    assert np.nanmedian(np.abs(in_colour.disparity_px[inner] - true_d[inner])) < 0.1
    assert not np.array_equal(in_colour.disparity_px, ours.disparity_px, equal_nan=True)
