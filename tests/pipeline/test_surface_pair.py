"""The epoch surface stage end to end on a rendered textured slope with exact truth (small images)."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from server.pipeline import stereo_surface
from server.pipeline.stereo_surface import (
    ReferenceSurface,
    SurfaceInputError,
    SurfaceParams,
    _band_from_coarse,
    _band_from_reference,
    surface_from_pair,
)
from tests.pipeline.rendered_slope import cameras, render, scene


@pytest.fixture(scope="module")
def pair():
    frame, tex, cell = scene()
    left, right = cameras()
    return frame, left, right, render(left, frame, tex, cell), render(right, frame, tex, cell)


@pytest.mark.parametrize("coarse_max_range_px", [160.0, 40.0])
def test_surface_of_a_plane_matches_truth(pair, coarse_max_range_px):
    # the range (~100 px) searched at full resolution, or (40) through one pyramid level at quarter size
    frame, left, right, il, ir = pair
    params = replace(SurfaceParams(), strip_rows=128, grid_step_px=1, coarse_max_range_px=coarse_max_range_px)
    out = surface_from_pair(il, ir, left, right, (450.0, 700.0), params)
    dist = frame.to_slope(out.cloud.xyz_m)[:, 2]
    assert len(out.cloud) > 0.6 * il.size
    # 1 px of disparity is ~3.7 m of depth here (f = 700 px, B = 150 m, Z = 550 m)
    assert np.median(np.abs(dist)) < 0.1
    assert np.mean(np.abs(dist) > 0.5) < 0.03  # 0.5 m is 0.13 px here
    assert abs(np.median(dist)) < 0.05
    # the fitted frame is the true slope frame
    assert float(out.frame.normal @ frame.normal) > 0.9999
    assert out.slope_grid.coverage > 0.5
    grid_err = np.abs(out.slope_grid.height_m - frame.to_slope(out.frame.origin_m)[2])
    assert np.nanmedian(grid_err) < 0.1 and np.nanpercentile(grid_err, 99) < 1.0  # 1 m = 0.27 px here
    # predicted precision is of the size of the observed error
    assert 0.02 < float(np.median(out.cloud.sigma_m)) < 0.3
    assert set(out.timings_s) >= {"rectify_s", "match_s", "triangulate_s", "grid_s"}
    assert out.qc["band"] == ("full-range" if coarse_max_range_px > 120 else "coarse-to-fine")


def test_reference_band_finds_a_moved_surface(pair):
    frame, left, right, il, ir = pair
    first = surface_from_pair(il, ir, left, right, (450.0, 700.0))
    assert len(first.cloud) > 0.6 * il.size  # the default: a point at every pixel
    _, tex, cell = scene()
    il2, ir2 = render(left, frame, tex, cell, bump_m=1.0), render(right, frame, tex, cell, bump_m=1.0)
    ref = ReferenceSurface(first.frame, first.slope_grid)
    second = surface_from_pair(il2, ir2, left, right, (450.0, 700.0), reference=ref)
    assert second.qc["band"] == "reference"
    d_lo, d_hi = first.qc["disparity_range_px"]
    assert 2 * second.qc["band_margin_px"] < 0.25 * (d_hi - d_lo)
    change = np.nanmedian(second.slope_grid.height_m - first.slope_grid.height_m)
    assert abs(change - 1.0) < 0.05


def test_blank_and_mismatched_inputs_are_refused(pair):
    _, left, right, il, ir = pair
    with pytest.raises(SurfaceInputError, match="texture"):
        surface_from_pair(np.full_like(il, 128), ir, left, right, (450.0, 700.0))
    with pytest.raises(SurfaceInputError, match="calibration says"):
        surface_from_pair(il[:-2], ir, left, right, (450.0, 700.0))


def test_fogged_pair_is_refused_by_its_matching_precision(pair):
    _, left, right, il, ir = pair
    rng = np.random.default_rng(7)

    def fog(img: np.ndarray) -> np.ndarray:
        low = 150.0 + (img.astype(np.float32) - 128.0) * 0.08 + rng.normal(0.0, 1.5, img.shape)
        return np.clip(np.round(low), 0, 255).astype(np.uint8)

    with pytest.raises(SurfaceInputError, match="precision"):
        surface_from_pair(fog(il), fog(ir), left, right, (450.0, 700.0))


def test_feature_band_and_fit_frame_find_the_plane(pair):
    frame, left, right, il, ir = pair
    params = replace(SurfaceParams(), strip_rows=128, band="features", rectify_frame="fit")
    out = surface_from_pair(il, ir, left, right, (450.0, 700.0), params)
    assert out.qc["band"] == "features" and out.qc["feature_matches"] >= params.min_feature_matches
    dist = frame.to_slope(out.cloud.xyz_m)[:, 2]
    assert len(out.cloud) > 0.6 * il.size
    assert np.median(np.abs(dist)) < 0.1 and np.mean(np.abs(dist) > 0.5) < 0.03


def test_feature_band_refuses_too_few_matches(pair):
    _, left, right, il, ir = pair
    params = replace(SurfaceParams(), band="features", min_feature_matches=10**6)
    with pytest.raises(SurfaceInputError, match="feature matches"):
        surface_from_pair(il, ir, left, right, (450.0, 700.0), params)


def test_unrelated_pictures_are_refused_with_what_the_filters_dropped(pair):
    """The right picture is unrelated noise: what SGBM finds is scattered islands, refused before any gate."""
    _, left, right, il, ir = pair
    rng = np.random.default_rng(3)
    ir_other = np.clip(rng.normal(128.0, 40.0, ir.shape), 0, 255).astype(np.uint8)
    with pytest.raises(SurfaceInputError, match=r"of the overlap matched \(left-right check rejected .*island"):
        surface_from_pair(il, ir_other, left, right, (450.0, 700.0))
    with pytest.raises(SurfaceInputError, match="calibration or orientation is wrong") as err:
        surface_from_pair(il, ir_other, left, right, (450.0, 700.0))
    assert "depth range" not in str(err.value)  # noise matches at no depth: the range is not blamed


@pytest.mark.parametrize("depth_range_m", [(2000.0, 3000.0), (100.0, 200.0)])
def test_a_depth_range_that_excludes_the_scene_is_named_as_the_cause(pair, depth_range_m):
    """The slope is ~555 m away: a range beyond or before it is blamed, with the depth a wide search finds."""
    _, left, right, il, ir = pair
    with pytest.raises(SurfaceInputError, match=r"median depth of 5\d\d(\.\d)? m, outside the depth range .*"
                                                r"depth_range_m\) is the likely cause") as err:
        surface_from_pair(il, ir, left, right, depth_range_m)
    assert "calibration or orientation is wrong" not in str(err.value)


def _sloped_pair(blank: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A rectified pair whose disparity runs 60-94 px over a plane, optionally with a blank patch; the truth."""
    h, w, pad = 384, 768, 120
    yy, xx = np.mgrid[0:h, 0:w]
    true_d = (60.0 + 0.04 * xx + 0.02 * yy).astype(np.float32)  # 10 px of change across the patch
    rng = np.random.default_rng(3)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (h, w + 2 * pad)).astype(np.float32), (0, 0), 1.5)
    if blank:
        base[130:250, pad + 300:pad + 560] = 128.0  # snow, a wet slab: nothing to match
    xs = (np.arange(w)[None, :] + pad - true_d).astype(np.float32)
    ys = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)).copy()
    left = np.clip(cv2.remap(base, xs, ys, cv2.INTER_CUBIC), 0, 255).astype(np.uint8)
    right = np.clip(base[:, pad:pad + w], 0, 255).astype(np.uint8)
    return left, right, true_d


def test_pyramid_band_carries_the_slope_across_a_blank_patch():
    """Where a pyramid level cannot match (a blank patch), the prediction follows the slope across it."""
    left, right, true_d = _sloped_pair(blank=True)
    pred, margin = _band_from_coarse(left, right, 0.0, 120.0, replace(SurfaceParams(), coarse_max_range_px=40.0))
    assert pred is not None  # one level at quarter size
    err = np.abs(pred - true_d)
    patch = err[140:240, 400:660]
    # background fill (coarse_refine=False) gave a median of 1.4 px and 9.4 px at worst: beyond the band
    assert float(np.median(patch)) < 0.8 and float(patch.max()) < 0.5 * margin
    assert float(np.median(err[:100])) < 0.3  # refined levels (the SGBM level alone: 0.56 px)


def test_a_range_narrow_at_full_resolution_needs_no_pyramid():
    """A range of at most coarse_max_range_px is searched whole at full resolution: no prediction, no margin."""
    left, right, _ = _sloped_pair(blank=False)
    assert _band_from_coarse(left, right, 0.0, 120.0, SurfaceParams()) == (None, 0.0)
    pred, _ = _band_from_coarse(left, right, 0.0, 200.0, SurfaceParams())
    assert pred is not None and pred.shape == left.shape


def test_pyramid_band_matches_each_level_only_around_the_area_of_interest(monkeypatch):
    """With an roi, every pyramid level matches the roi grown by a halo, and the band inside is as good."""
    left, right, true_d = _sloped_pair(blank=False)
    roi = np.zeros(left.shape, bool)
    roi[96:288, 200:456] = True  # a sixth of the image
    params = replace(SurfaceParams(), coarse_max_range_px=40.0)  # two levels for this small pair
    whole, _ = _band_from_coarse(left, right, 0.0, 200.0, params)
    seen: list[np.ndarray | None] = []
    real = stereo_surface.match_pair

    def spy(ls, rs, lo, hi, params, **kw):  # type: ignore[no-untyped-def]
        seen.append(kw.get("roi"))
        return real(ls, rs, lo, hi, params, **kw)

    monkeypatch.setattr(stereo_surface, "match_pair", spy)
    part, _ = _band_from_coarse(left, right, 0.0, 200.0, params, roi)
    assert len(seen) == 2  # the coarsest level (1/16) and one guided level (1/4)
    for level_roi in seen:
        assert level_roi is not None
        h, w = level_roi.shape
        small = cv2.resize(roi.astype(np.uint8), (w, h), interpolation=cv2.INTER_AREA) > 0
        assert level_roi[small].all()  # the whole roi at every level
    assert seen[-1] is not None and seen[-1].mean() < 0.4  # the finest level not the whole image (halo 8 px)
    err, change = np.abs(part - true_d)[roi], np.abs(part - whole)[roi]
    assert float(np.median(err)) < 0.3
    assert float(np.median(change)) < 0.1


def test_reference_band_interpolates_across_a_hole_in_the_reference(pair):
    """Cells missing from the reference: the predicted disparity there follows the slope, not one side."""
    _, left, right, il, ir = pair
    first = surface_from_pair(il, ir, left, right, (450.0, 700.0))
    grid = first.slope_grid
    rows, cols = grid.height_m.shape
    holed = grid.height_m.copy()
    holed[rows // 3:rows // 3 + rows // 4, cols // 3:2 * cols // 3] = np.nan
    whole, _ = _band_from_reference(first.rect, ReferenceSurface(first.frame, grid), SurfaceParams())
    gap, _ = _band_from_reference(first.rect, ReferenceSurface(first.frame, replace(grid, height_m=holed)),
                                  SurfaceParams())
    err = np.abs(gap - whole)
    ys, xs = np.nonzero(err > 0.05)
    core = err[ys.min() + 20:ys.max() - 20, xs.min() + 20:xs.max() - 20]  # the hole's footprint, ~80 x 200 px
    # disparity runs 0.32 px per row here; the farther side's value gave 1.1 px (median) and 3.8 px at worst,
    # a Gaussian fill across the hole 4.8 and 8.9 px
    assert float(np.median(core)) < 0.5 and float(err.max()) < 3.0


def test_pyramid_and_reference_band_give_the_same_surface(pair):
    """Issue #29.1: the reference band (every later epoch) and the pyramid band (the first) start the sub-pixel
    refinement at different disparities; iterated to convergence they agree (3 fixed iterations: -8 mm median,
    2.5 cm mean difference, 11 cm at the 90th percentile; 1 px is ~3.7 m of depth here), so epochs can mix them."""
    _, left, right, il, ir = pair
    pyramid = replace(SurfaceParams(), coarse_max_range_px=40.0)  # one level at quarter size for this range
    first = surface_from_pair(il, ir, left, right, (450.0, 700.0), pyramid)
    assert first.qc["band"] == "coarse-to-fine"
    again = surface_from_pair(il, ir, left, right, (450.0, 700.0), pyramid,
                              reference=ReferenceSurface(first.frame, first.slope_grid))
    assert again.qc["band"] == "reference"
    diff = again.slope_grid.height_m - first.slope_grid.height_m
    assert np.isfinite(diff).mean() > 0.5
    assert abs(float(np.nanmedian(diff))) < 0.005 and abs(float(np.nanmean(diff))) < 0.01  # now -0.4 / -6 mm
    assert float(np.nanpercentile(np.abs(diff), 90)) < 0.04
    for out in (first, again):
        assert 1 <= out.qc["lsm_iterations"] <= SurfaceParams().match.subpixel.max_iterations
        assert 0.0 <= out.qc["lsm_final_step_px"] <= 0.1  # the 90th percentile: the last 10 % restless
        assert out.qc["lsm_step_tol_px"] == SurfaceParams().match.subpixel.step_tol_px


def test_strips_matched_two_at_a_time_give_the_surface_of_one_after_the_other(pair):
    """Strips are matched in parallel threads (strip_threads): the same points and grids, bit for bit."""
    _frame, left, right, il, ir = pair
    one, two = (surface_from_pair(il, ir, left, right, (450.0, 700.0),
                                  replace(SurfaceParams(), strip_rows=96, strip_threads=k)) for k in (1, 2))
    for a, b in ((one.cloud.xyz_m, two.cloud.xyz_m), (one.cloud.sigma_m, two.cloud.sigma_m),
                 (one.cloud.rgb, two.cloud.rgb), (one.cloud.pixel_rc, two.cloud.pixel_rc),
                 (one.slope_grid.height_m, two.slope_grid.height_m), (one.map_grid.height_m, two.map_grid.height_m),
                 (one.slope_grid.ortho_rgb, two.slope_grid.ortho_rgb)):
        np.testing.assert_array_equal(a, b)
    assert one.qc == two.qc


def test_on_cloud_sees_the_cloud_before_the_grids(pair, monkeypatch):
    _frame, left, right, il, ir = pair
    seen = []

    def grid_after_cloud(*args, **kwargs):
        assert seen, "the grid was made before on_cloud was called"
        return real(*args, **kwargs)

    real = stereo_surface.slope_surface
    monkeypatch.setattr(stereo_surface, "slope_surface", grid_after_cloud)
    out = surface_from_pair(il, ir, left, right, (450.0, 700.0), replace(SurfaceParams(), strip_rows=128),
                            on_cloud=seen.append)
    assert len(seen) == 1 and seen[0] is out.cloud
