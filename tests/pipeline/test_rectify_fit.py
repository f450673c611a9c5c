"""The 'fit' rectified frame holds both images of a strongly convergent pair; the default frame is unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from server.pipeline.rectify import original_to_rectified, rectify_pair, row_difference_px
from shared.geometry.camera import Camera, CameraModel, Pose
from shared.geometry.rotation import look_at_r_cw


def convergent_pair() -> tuple[Camera, Camera, np.ndarray]:
    """Two cameras 260 m apart, ~45 degrees convergent on a point 300 m away, different lenses."""
    target = np.array([0.0, 330.0, 0.0])
    c_l, c_r = np.array([-120.0, 0.0, 0.0]), np.array([130.0, 60.0, 40.0])
    left = Camera(CameraModel(600, 400, 660.0, 660.0, 301.0, 198.0, -0.05, 0.02), Pose(c_l, look_at_r_cw(c_l, target)))
    right = Camera(CameraModel(600, 400, 925.0, 925.0, 297.0, 203.0, 0.03), Pose(c_r, look_at_r_cw(c_r, target)))
    return left, right, target


def seen_by_both(left: Camera, right: Camera, target: np.ndarray) -> np.ndarray:
    """Random points around the target that both original images see."""
    pts = target + np.random.default_rng(1).uniform(-120.0, 120.0, (4000, 3))
    ok = np.ones(len(pts), bool)
    for cam in (left, right):
        uv = cam.project(pts)
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] <= cam.model.width_px - 1) & (uv[:, 1] >= 0)
        ok &= uv[:, 1] <= cam.model.height_px - 1
    return pts[ok]


def inside(rect, uv: np.ndarray) -> np.ndarray:
    return (uv[:, 0] >= 0) & (uv[:, 0] <= rect.width_px - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= rect.height_px - 1)


def test_fit_frame_holds_every_point_both_cameras_see():
    left, right, target = convergent_pair()
    axes = np.degrees(np.arccos(left.pose.r_cw[:, 2] @ right.pose.r_cw[:, 2]))
    assert 30.0 < axes < 50.0
    pts = seen_by_both(left, right, target)
    assert len(pts) > 200
    for frame, must_hold in (("centre", False), ("fit", True)):
        rect = rectify_pair(left, right, frame=frame)
        ul = original_to_rectified(rect, "left", left.project(pts))
        ur = original_to_rectified(rect, "right", right.project(pts))
        np.testing.assert_allclose(ul[:, 1], ur[:, 1], atol=1e-6)
        both = inside(rect, ul) & inside(rect, ur)
        assert both.all() == must_hold  # the centred frame loses some of them on this pair
    assert rect.width_px * rect.height_px <= 4.0 * 600 * 400


def test_default_frame_is_the_centred_one():
    left, right, _ = convergent_pair()
    a, b = rectify_pair(left, right), rectify_pair(left, right, frame="centre")
    assert (a.width_px, a.height_px) == (600, 400)
    assert (a.cx_left_px, a.cx_right_px, a.cy_px, a.focal_px) == (b.cx_left_px, b.cx_right_px, b.cy_px, b.focal_px)
    np.testing.assert_array_equal(a.map_left[0], b.map_left[0])
    # the original image centres stay at the canvas centre (left exactly, rows on average)
    c = original_to_rectified(a, "left", np.array([[299.5, 199.5]]))[0]
    assert abs(c[0] - 299.5) < 1e-6
    with pytest.raises(ValueError, match="frame"):
        rectify_pair(left, right, frame="wide")


def test_fit_frame_is_capped():
    left, right, _ = convergent_pair()
    rect = rectify_pair(left, right, frame="fit", max_pixels_factor=1.0)
    assert rect.width_px * rect.height_px <= 600 * 400


def test_row_difference_matches_the_rectified_rows_of_both_frames():
    left, right, target = convergent_pair()
    pts = seen_by_both(left, right, target)
    ua = left.project(pts) + np.random.default_rng(2).normal(0.0, 0.5, (len(pts), 2))  # off-epipolar noise
    ub = right.project(pts)
    got = row_difference_px(left, right, ua, ub)
    assert np.abs(got).max() > 0.3  # the noise shows as a row difference
    for frame in ("centre", "fit"):
        rect = rectify_pair(left, right, frame=frame)
        want = original_to_rectified(rect, "left", ua)[:, 1] - original_to_rectified(rect, "right", ub)[:, 1]
        np.testing.assert_allclose(got, want, atol=1e-6)
