"""The per-chip and per-point samplers the matchers call most often: parabola peaks on float32 surfaces,
bilinear patches and grid samples by flat index, against their definitions."""

from __future__ import annotations

import cv2
import numpy as np

from server.pipeline.grid import sample_bilinear
from server.pipeline.similarity import sample_patches, subpixel_peak
from server.pipeline.surface import to_frame
from shared.geometry.slope_frame import SlopeFrame


def test_peak_of_a_sampled_paraboloid_in_float32_and_float64() -> None:
    rows, cols = np.mgrid[0:9, 0:11].astype(np.float64)
    surface = 1.0 - 0.05 * (cols - 4.3) ** 2 - 0.08 * (rows - 5.2) ** 2
    c, r = subpixel_peak(surface, 5, 4)
    assert abs(c - 4.3) < 1e-9 and abs(r - 5.2) < 1e-9
    as32 = surface.astype(np.float32)
    assert subpixel_peak(as32, 5, 4) == subpixel_peak(as32.astype(np.float64), 5, 4)
    flat = np.ones((3, 3))  # no curvature: the integer peak
    assert subpixel_peak(flat, 1, 1) == (1.0, 1.0)
    off = np.array([[0.0, 0.0, 0.0], [1.5, 1.0, 0.0], [0.0, 0.0, 0.0]])  # not a maximum: the step is clipped
    assert subpixel_peak(off, 1, 1) == (0.5, 1.0)


def test_patches_match_opencv_subpixel_rectangles() -> None:
    rng = np.random.default_rng(4)
    image = rng.uniform(0, 255, (60, 80)).astype(np.float32)
    cols = np.array([10.25, 40.5, 70.75, 0.3, 79.2])
    rows = np.array([12.5, 30.125, 45.0, 0.7, 59.1])
    got = sample_patches(image, cols, rows, (7, 9))
    for k in range(len(cols)):
        want = cv2.getRectSubPix(image, (9, 7), (float(cols[k]), float(rows[k])))
        np.testing.assert_allclose(got[k], want, atol=0.02)  # OpenCV interpolates in fixed point


def test_grid_samples_follow_the_bilinear_definition_and_its_nan_rules() -> None:
    rng = np.random.default_rng(5)
    grid = rng.normal(size=(20, 30))
    grid[7, 11] = np.nan
    cols = np.array([3.25, 10.5, 11.0, 29.0, 29.5, -0.5, 5.0, np.nan])
    rows = np.array([4.75, 6.5, 7.0, 19.0, 3.0, 2.0, 19.0, 1.0])
    got = sample_bilinear(grid, cols, rows)
    c0, r0 = 3, 4
    want0 = (grid[r0, c0] * 0.75 * 0.25 + grid[r0, c0 + 1] * 0.25 * 0.25 + grid[r0 + 1, c0] * 0.75 * 0.75
             + grid[r0 + 1, c0 + 1] * 0.25 * 0.75)
    assert got[0] == want0
    assert np.isnan(got[1]) and np.isnan(got[2])  # next to, and on, the missing cell
    assert got[3] == grid[19, 29]  # the last cell itself: no neighbour needed
    assert np.isnan(got[4]) and np.isnan(got[5]) and np.isnan(got[7])  # beyond the grid, NaN position
    assert got[6] == grid[19, 5]
    strided = np.asfortranarray(grid)[::1, ::1]
    np.testing.assert_array_equal(sample_bilinear(strided, cols, rows), got)


def test_slope_coordinates_by_columns_are_the_frame_product() -> None:
    frame = SlopeFrame.from_normal(np.array([0.3, -0.5, 0.8]), np.array([1200.0, 5300.0, 640.0]))
    rng = np.random.default_rng(6)
    xyz = np.array([1200.0, 5300.0, 640.0]) + rng.uniform(-80, 80, (5000, 3))
    want = (xyz - frame.origin_m) @ frame.axes.T
    for points in (xyz, xyz.astype(np.float32)):
        got = to_frame(frame, points)
        assert got.shape == (5000, 3) and got.dtype == np.float64
        np.testing.assert_allclose(got, (points.astype(np.float64) - frame.origin_m) @ frame.axes.T, atol=1e-9)
    np.testing.assert_allclose(to_frame(frame, xyz), want, atol=1e-9)
