"""Rectification from two exterior orientations: rows align, maps round-trip, rotations match OpenCV."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from server.pipeline.rectify import (
    RectifyError,
    original_to_rectified,
    rectified_to_original,
    rectify_pair,
    remap_image,
    valid_mask,
)
from shared.geometry.camera import Camera, CameraModel, Pose
from shared.geometry.rotation import look_at_r_cw, rz


def stereo_cameras(distorted: bool = True) -> tuple[Camera, Camera, np.ndarray]:
    """Two convergent cameras 150 m apart looking at a slope ~550 m away (seed 002 geometry, scaled image)."""
    k = (-0.04, 0.08, 2e-5, -1e-5, 0.0) if distorted else (0.0,) * 5
    model = CameraModel(700, 468, 975.0, 975.0, 352.0, 231.0, k[0], k[1], k[2], k[3], k[4])
    target = np.array([0.0, 550.0, 100.0])
    c_left = np.array([-75.0, 0.0, 0.0])
    c_right = np.array([75.0, 0.0, -8.0])
    left = Camera(model, Pose(c_left, look_at_r_cw(c_left, target, 0.002)))
    right = Camera(model, Pose(c_right, look_at_r_cw(c_right, target + np.array([3.0, 0.0, 2.0]), -0.001)))
    return left, right, target


def test_corresponding_points_share_a_row():
    left, right, target = stereo_cameras()
    rect = rectify_pair(left, right)
    rng = np.random.default_rng(0)
    pts = target + rng.uniform([-60, -40, -50], [60, 40, 50], (200, 3))
    uv_l, uv_r = left.project(pts), right.project(pts)
    rl, rr = original_to_rectified(rect, "left", uv_l), original_to_rectified(rect, "right", uv_r)
    np.testing.assert_allclose(rl[:, 1], rr[:, 1], atol=1e-6)
    depth = (pts - left.pose.centre_m) @ rect.r_cw_rect[:, 2]
    np.testing.assert_allclose(rl[:, 0] - rr[:, 0], [rect.disparity_for_depth(z) for z in depth], rtol=1e-9)


def test_maps_send_rectified_pixels_back_to_original_pixels():
    left, right, _ = stereo_cameras()
    rect = rectify_pair(left, right)
    rng = np.random.default_rng(1)
    uv = rng.uniform([50, 50], [650, 420], (100, 2))
    for side in ("left", "right"):
        mx, my = rect.map_left if side == "left" else rect.map_right
        back = rectified_to_original(rect, side, uv)
        xi, yi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        at_int = rectified_to_original(rect, side, np.stack([xi, yi], 1).astype(float))
        np.testing.assert_allclose(np.stack([mx[yi, xi], my[yi, xi]], 1), at_int, atol=0.02)
        np.testing.assert_allclose(original_to_rectified(rect, side, back), uv, atol=1e-6)


def test_rotations_agree_with_opencv_stereo_rectify():
    left, right, _ = stereo_cameras(distorted=False)
    rect = rectify_pair(left, right)
    r = right.pose.r_wc @ left.pose.r_cw
    t = right.pose.r_wc @ (left.pose.centre_m - right.pose.centre_m)
    m = left.model
    r1, r2, *_ = cv2.stereoRectify(m.k_matrix, m.dist_coeffs, m.k_matrix, m.dist_coeffs,
                                   (m.width_px, m.height_px), r, t.reshape(3, 1))
    # R1 maps original left camera coordinates into the rectified frame; the baseline axis must agree
    ours_r1 = rect.r_cw_rect.T @ left.pose.r_cw
    ours_r2 = rect.r_cw_rect.T @ right.pose.r_cw
    np.testing.assert_allclose(np.abs(ours_r1[0]), np.abs(r1[0]), atol=1e-9)
    np.testing.assert_allclose(np.abs(ours_r2[0]), np.abs(r2[0]), atol=1e-9)
    # both agree on the mean optical axis up to OpenCV's choice of in-plane rotation (small)
    assert float(ours_r1[2] @ r1[2]) > 0.999


def test_rectified_images_keep_most_of_the_frame():
    left, right, _ = stereo_cameras()
    rect = rectify_pair(left, right)
    assert valid_mask(rect, "left").mean() > 0.85 and valid_mask(rect, "right").mean() > 0.85
    img = np.full((468, 700), 200, np.uint8)
    out = remap_image(img, rect.map_left)
    assert out.shape == (468, 700) and out[234, 350] == 200


def test_impossible_pairs_are_refused():
    left, right, _ = stereo_cameras()
    with pytest.raises(RectifyError, match="coincide"):
        rectify_pair(left, Camera(left.model, left.pose))
    with pytest.raises(RectifyError, match="swap"):
        rectify_pair(right, left)
    away = Camera(right.model, Pose(right.pose.centre_m, right.pose.r_cw @ rz(np.pi) @ np.diag([1.0, -1, -1])))
    with pytest.raises(RectifyError):
        rectify_pair(left, away)


@pytest.mark.parametrize("below", [True, False])
def test_a_baseline_along_the_image_columns_is_rectified_with_the_picture_on_its_side(below):
    # one camera 0.1 m above the other, both 0.6 m from an object (a close-range rig mounted vertically)
    model = CameraModel(700, 468, 975.0, 975.0, 352.0, 231.0, -0.04, 0.08, 2e-5, -1e-5, 0.0)
    target = np.array([0.0, 0.6, 0.0])
    c_top, c_bottom = np.array([0.0, 0.0, 0.05]), np.array([0.0, 0.0, -0.05])
    top = Camera(model, Pose(c_top, look_at_r_cw(c_top, target, 0.0)))
    bottom = Camera(model, Pose(c_bottom, look_at_r_cw(c_bottom, target, 0.0)))
    left, right = (top, bottom) if below else (bottom, top)
    rect = rectify_pair(left, right)
    assert (rect.width_px, rect.height_px) == (468, 700)  # the picture lies on its side: the canvas holds it
    assert valid_mask(rect, "left").mean() > 0.85 and valid_mask(rect, "right").mean() > 0.85
    rng = np.random.default_rng(2)
    pts = target + rng.uniform([-0.15, -0.05, -0.1], [0.15, 0.05, 0.1], (200, 3))
    rl = original_to_rectified(rect, "left", left.project(pts))
    rr = original_to_rectified(rect, "right", right.project(pts))
    np.testing.assert_allclose(rl[:, 1], rr[:, 1], atol=1e-6)
    depth = (pts - left.pose.centre_m) @ rect.r_cw_rect[:, 2]
    np.testing.assert_allclose(rl[:, 0] - rr[:, 0], [rect.disparity_for_depth(z) for z in depth], rtol=1e-9)
