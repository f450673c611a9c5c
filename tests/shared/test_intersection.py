"""Forward intersection: one implementation for the attitude study, the pair adjustment and point tracking."""

from __future__ import annotations

import numpy as np

from shared.geometry.intersection import intersect_rays


def test_exact_rays_meet_at_the_point() -> None:
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0, 0.0], [150.0, 0.0, -10.0]])
    pts = rng.uniform([-100, 400, 50], [100, 700, 200], size=(20, 3))
    dirs = pts[None] - centres[:, None]
    np.testing.assert_allclose(intersect_rays(centres, dirs), pts, atol=1e-8)


def test_skew_rays_give_the_midpoint_of_their_common_perpendicular() -> None:
    centres = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 1.0]])
    dirs = np.array([[[0.0, 1.0, 0.0]], [[-1.0, 1.0, 0.0]]])  # closest at (0, 10, 0) and (0, 10, 1)
    np.testing.assert_allclose(intersect_rays(centres, dirs), [[0.0, 10.0, 0.5]], atol=1e-9)


def test_parallel_or_non_finite_rays_give_nan_not_an_exception() -> None:
    centres = np.array([[0.0, 0.0, 0.0], [150.0, 0.0, 0.0]])
    dirs = np.array([[[0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.2, 1.0, 0.0]],
                     [[0.0, 1.0, 0.0], [np.nan, 1.0, 0.0], [-0.2, 1.0, 0.0]]])
    out = intersect_rays(centres, dirs)
    assert np.isnan(out[0]).all() and np.isnan(out[1]).all()
    np.testing.assert_allclose(out[2], [75.0, 375.0, 0.0], atol=1e-9)


def test_an_empty_bundle_gives_no_points_not_an_exception() -> None:
    centres = np.array([[0.0, 0.0, 0.0], [150.0, 0.0, 0.0]])
    out = intersect_rays(centres, np.empty((2, 0, 3)))
    assert out.shape == (0, 3)
