"""Camera geometry agrees with OpenCV and with itself."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.geometry.camera import Camera, CameraModel, Pose
from shared.geometry.rotation import look_at_r_cw, matrix_to_opk, opk_deg_to_r_cw, opk_to_matrix, r_cw_to_opk_deg

MODEL = CameraModel(5616, 3744, 7800.0, 7801.0, 2810.3, 1869.7, k1=-0.05, k2=0.12, p1=2e-4, p2=-1e-4, k3=-0.3)


def test_projection_matches_opencv() -> None:
    rng = np.random.default_rng(1)
    centre = np.array([100.0, -50.0, 30.0])
    pose = Pose(centre, look_at_r_cw(centre, np.array([0.0, 500.0, 200.0]), roll_rad=0.01))
    points = np.array([0.0, 500.0, 200.0]) + rng.uniform(-150, 150, (200, 3))
    ours = Camera(MODEL, pose).project(points)
    rvec, _ = cv2.Rodrigues(pose.r_wc)
    tvec = -pose.r_wc @ centre
    theirs, _ = cv2.projectPoints(points, rvec, tvec, MODEL.k_matrix, MODEL.dist_coeffs)
    assert np.abs(ours - theirs.reshape(-1, 2)).max() < 1e-6


def test_rays_invert_projection() -> None:
    centre = np.zeros(3)
    pose = Pose(centre, look_at_r_cw(centre, np.array([10.0, 600.0, 150.0])))
    camera = Camera(MODEL, pose)
    grid = np.stack(np.meshgrid(np.linspace(0, 5615, 9), np.linspace(0, 3743, 7)), axis=-1).reshape(-1, 2)
    rays = camera.rays(grid)
    back = camera.project(centre + 550.0 * rays)
    assert np.abs(back - grid).max() < 1e-6


def test_scaled_model_keeps_pixel_centres() -> None:
    half = MODEL.scaled(0.5)
    assert (half.width_px, half.height_px) == (2808, 1872)
    # the top-left pixel's outer corner (-0.5, -0.5) stays the outer corner
    assert half.cx_px == pytest.approx((MODEL.cx_px + 0.5) * 0.5 - 0.5)


angles = st.floats(-170.0, 170.0)


@settings(max_examples=200, deadline=None)
@given(omega=angles, phi=st.floats(-85.0, 85.0), kappa=angles)
def test_opk_round_trip(omega: float, phi: float, kappa: float) -> None:
    back = r_cw_to_opk_deg(opk_deg_to_r_cw(omega, phi, kappa))
    assert back == pytest.approx((omega, phi, kappa), abs=1e-9)
    m = opk_to_matrix(math.radians(omega), math.radians(phi), math.radians(kappa))
    assert np.allclose(m @ m.T, np.eye(3))
    assert matrix_to_opk(m) == pytest.approx(tuple(map(math.radians, (omega, phi, kappa))), abs=1e-12)


def test_omega_90_looks_horizontally_north() -> None:
    r_cw = opk_deg_to_r_cw(90.0, 0.0, 0.0)
    forward_world = r_cw @ np.array([0.0, 0.0, 1.0])
    assert np.allclose(forward_world, [0.0, 1.0, 0.0])
