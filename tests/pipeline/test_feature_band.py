"""Tie-point disparities for the search band of convergent pairs: the consistency test and the band itself."""

from __future__ import annotations

import numpy as np

from server.pipeline.feature_band import consistent, interpolate_disparity


def _steep_plane(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Tie points on a disparity plane as steep as the Belvedere pair's (-1.25 and 2.1 px per px)."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform([0.0, 0.0], [800.0, 400.0], (n, 2))
    return pts, 100.0 - 1.25 * pts[:, 0] + 2.1 * pts[:, 1] + rng.normal(0.0, 0.5, n)


def test_consistency_keeps_ties_on_a_steep_plane_and_drops_the_wrong_ones() -> None:
    pts, disp = _steep_plane(300, 1)
    wrong = np.zeros(len(disp), bool)
    wrong[::15] = True
    disp = np.where(wrong, disp + np.where(np.arange(len(disp)) % 2 == 0, 25.0, -25.0), disp)
    keep = consistent(pts, disp)
    assert not keep[wrong].any()
    assert keep[~wrong].mean() > 0.97  # a neighbours' median test keeps about half of them here


def test_consistency_with_few_ties_keeps_them_all() -> None:
    pts, disp = _steep_plane(6, 2)
    assert consistent(pts, disp).all()


def test_interpolated_band_follows_the_steep_plane() -> None:
    pts, disp = _steep_plane(300, 3)
    band = interpolate_disparity(pts, disp, (400, 800))
    yy, xx = np.mgrid[40:360, 40:760]
    truth = 100.0 - 1.25 * xx + 2.1 * yy
    assert np.median(np.abs(band[40:360, 40:760] - truth)) < 1.0
