"""The normalised median test on dense vector fields: wrong peaks go, real gradients and noise stay."""

from __future__ import annotations

import numpy as np

from server.pipeline.vector_outliers import median_test


def _grid(step_m: float = 1.0, n: int = 30) -> np.ndarray:
    yy, xx = np.mgrid[0:n, 0:n] * step_m
    return np.column_stack([xx.ravel(), yy.ravel(), np.zeros(n * n)])


def test_gross_errors_in_a_noisy_field_are_rejected_and_nothing_else():
    rng = np.random.default_rng(3)
    start = _grid()
    delta = np.array([0.20, -0.30, -0.10]) + rng.normal(0, 0.015, (len(start), 3))  # 1.5 cm matching noise
    bad = np.array([45, 300, 301, 777])
    delta[bad] += np.array([[0.6, 0.0, 0.0], [0.0, -0.4, 0.3], [0.1, 0.1, 0.1], [-0.8, 0.5, 1.5]])
    keep = median_test(start, delta, eps_m=0.03, radius_m=3.0)
    assert not keep[bad].any()
    assert keep.sum() >= len(start) - len(bad) - 3  # at most a few noise vectors lost (of 896)


def test_a_smooth_but_steep_field_passes_whole():
    start = _grid()
    # a slide edge smeared over 10 m: moves from 0 to 0.5 m, plus a rotation; no vector is wrong
    x, y = start[:, 0], start[:, 1]
    ramp = 0.5 / (1 + np.exp(-(x - 15.0) / 2.0))
    delta = np.column_stack([ramp + 0.004 * y, -0.004 * x, -0.3 * ramp])
    assert median_test(start, delta, eps_m=0.03, radius_m=3.0).all()


def test_vectors_without_enough_neighbours_are_kept():
    start = _grid(step_m=10.0, n=4)  # neighbours 10 m apart, beyond the 3 m reach
    delta = np.zeros((len(start), 3))
    delta[5] = (2.0, 0.0, 0.0)
    assert median_test(start, delta, eps_m=0.03, radius_m=3.0).all()
    assert median_test(start[:3], delta[:3], eps_m=0.03, radius_m=50.0).all()  # three vectors: no judgement
    # in reach, the same vector is an outlier
    assert not median_test(start, delta, eps_m=0.03, radius_m=25.0)[5]
