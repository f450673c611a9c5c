"""Triangulation: exact points back from exact disparities, precision as Z^2/(fB) sigma_d, Middlebury depth."""

from __future__ import annotations

import numpy as np
import pytest

from server.pipeline.rectify import original_to_rectified, rectify_pair
from server.pipeline.triangulate import depth_precision_m, predicted_disparity, rows_times, triangulate
from tests.pipeline.test_rectify import stereo_cameras


def test_points_come_back_from_their_disparity():
    left, right, target = stereo_cameras()
    rect = rectify_pair(left, right)
    rng = np.random.default_rng(2)
    pts = target + rng.uniform([-50, -30, -40], [50, 30, 40], (300, 3))
    col, row, d = predicted_disparity(rect, pts)
    # put the exact disparity on a grid where the points fall (snap to pixel centres and move the points there)
    h, w = rect.height_px, rect.width_px
    ci, ri = np.round(col).astype(int), np.round(row).astype(int)
    keep = (ci >= 0) & (ci < w) & (ri >= 0) & (ri < h)
    disp = np.full((h, w), np.nan, np.float32)
    sigma = np.full((h, w), np.nan, np.float32)
    disp[ri[keep], ci[keep]] = d[keep]
    sigma[ri[keep], ci[keep]] = 0.1
    colour = np.zeros((h, w, 3), np.uint8)
    colour[..., 2] = 255  # BGR red
    cloud = triangulate(rect, disp, sigma, colour)
    assert len(cloud) >= 0.9 * keep.sum()
    # re-project: the triangulated points must land on their pixel with their disparity
    c2, r2, d2 = predicted_disparity(rect, cloud.xyz_m)
    np.testing.assert_allclose(c2, cloud.pixel_rc[:, 1], atol=1e-6)
    np.testing.assert_allclose(r2, cloud.pixel_rc[:, 0], atol=1e-6)
    np.testing.assert_allclose(d2, disp[cloud.pixel_rc[:, 0], cloud.pixel_rc[:, 1]], atol=1e-3)
    assert (cloud.rgb == [255, 0, 0]).all()
    # precision: at least the normal-case depth precision, at most a few % more (off-axis rays are longer)
    z = (cloud.xyz_m - left.pose.centre_m) @ rect.r_cw_rect[:, 2]
    theory = z * z / (rect.focal_px * rect.baseline_m) * 0.1
    assert np.all(cloud.sigma_m >= theory * 0.999) and np.all(cloud.sigma_m <= theory * 1.2)


def test_original_pixels_of_a_world_point_triangulate_to_it():
    left, right, target = stereo_cameras()
    rect = rectify_pair(left, right)
    p = target + np.array([[10.0, -5.0, 12.0]])
    rl = original_to_rectified(rect, "left", left.project(p))
    rr = original_to_rectified(rect, "right", right.project(p))
    d = rl[0, 0] - rr[0, 0]
    z = rect.focal_px * rect.baseline_m / (d - rect.doffs_px)
    np.testing.assert_allclose(z, (p[0] - left.pose.centre_m) @ rect.r_cw_rect[:, 2], rtol=1e-9)


def test_seed_002_theoretical_precision():
    # 150 m base, 500-650 m, f = 7800 px, 0.25 px: seed 002 sect. 2.2 quotes ca. 5.5 to 9 cm
    near = depth_precision_m(500.0, 7800.0, 150.0, 0.25)
    far = depth_precision_m(650.0, 7800.0, 150.0, 0.25)
    assert 0.05 < near < 0.06 and 0.085 < far < 0.095


@pytest.mark.parametrize("n", [0, 1, 2, 3, 8191, 8192, 8193, 8194, 16385, 250_003])
def test_rows_times_is_the_whole_product_to_the_bit(n):
    rng = np.random.default_rng(n)
    a = rng.normal(size=(n, 3)) * np.array([120.0, 80.0, 640.0])
    m = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    np.testing.assert_array_equal(rows_times(a, m.T), a @ m.T)
    np.testing.assert_array_equal(rows_times(a, m), a @ m)
