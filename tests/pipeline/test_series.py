"""Time series: robust moving average through a 40 cm gross error, velocity/acceleration with uncertainty,
point displacement from vectors, eq. 18 cubic field and grid medians."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

from server.pipeline.aggregate import fit_cubic_field, grid_medians
from server.pipeline.series import (
    days_since,
    displacement_at,
    estimate_kinematics,
    kinematics_at,
    robust_moving_average,
)


def test_moving_average_survives_single_40cm_gross_error() -> None:
    rng = np.random.default_rng(0)
    t = np.arange(60.0)  # daily epochs
    truth = 0.004 * t + 0.00005 * t**2  # accelerating, metres
    obs = truth + rng.normal(0, 0.03, t.size)  # seed 002: 2-4 cm repeatability
    obs[27] -= 0.40  # the seed's negative 40 cm peak
    ma = robust_moving_average(t, obs, window_days=7.0)
    assert ma.rejected[27] and ma.rejected.sum() <= 2
    assert abs(ma.value[27] - truth[27]) < 0.03
    inner = slice(4, -4)
    assert float(np.sqrt(np.mean((ma.value[inner] - truth[inner]) ** 2))) < 0.02
    plain = np.convolve(obs, np.ones(7) / 7, mode="same")
    assert abs(plain[27] - truth[27]) > 0.05  # a plain mean would carry the error
    assert np.all(ma.sigma[inner] > 0) and np.all(ma.sigma[inner] < 0.03)


def test_velocity_and_acceleration_with_uncertainty() -> None:
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 90.0, 1.0)
    v0, acc = 0.004, 0.0001
    truth = v0 * t + 0.5 * acc * t**2
    sig = np.full(t.size, 0.01)
    kin = estimate_kinematics(t, truth + rng.normal(0, 0.01, t.size), sig, window_days=30.0)
    mid = 45
    assert kin.velocity[mid] == pytest.approx(v0 + acc * t[mid], abs=3 * kin.velocity_sigma[mid])
    assert kin.acceleration[mid] == pytest.approx(acc, abs=3 * kin.acceleration_sigma[mid])
    assert 0 < kin.velocity_sigma[mid] < 0.001 and 0 < kin.acceleration_sigma[mid] < 0.0001
    exact = estimate_kinematics(t, truth, None, window_days=30.0)
    np.testing.assert_allclose(exact.velocity[15:-15], v0 + acc * t[15:-15], atol=1e-9)
    np.testing.assert_allclose(exact.acceleration, acc, atol=1e-9)
    few = estimate_kinematics(np.array([0.0, 1.0]), np.array([0.0, 1.0]))
    assert np.isnan(few.velocity).all() and few.notes[0] == "2 point(s) in the 30-day window; need 3"


def test_gappy_series_give_no_estimate_with_the_reason_never_an_exception() -> None:
    """Today's fit raised "math domain error" here: one sample in a window, a quadratic on two times."""
    t = np.array([0.0, 1.0, 20.0, 40.0, 41.0, 41.0, 41.0, 41.0, 80.0])
    y = 0.01 * t
    kin = estimate_kinematics(t, y, np.full(t.size, 0.01), window_days=14.0)
    assert np.isnan(kin.velocity[2]) and "1 point(s) in the 14-day window" in str(kin.notes[2])
    at_41 = kinematics_at(t, y, 41.0, window_days=14.0)
    assert at_41.velocity_m_per_day == pytest.approx(0.01) and at_41.acceleration_m_per_day2 is None
    assert at_41.note is not None and "5 good point(s) at 2 time(s)" in at_41.note and "need 5 at 3" in at_41.note
    same_time = kinematics_at(np.array([5.0, 5.0, 5.0]), np.array([0.0, 0.1, 0.2]), 5.0)
    assert same_time.velocity_m_per_day is None and "share one time" in str(same_time.note)
    nothing = kinematics_at(np.array([1.0, 2.0]), np.array([np.nan, np.nan]), 2.0)
    assert nothing.note == "no finite values"
    with pytest.raises(ValueError, match="differ"):
        kinematics_at(np.arange(3.0), np.arange(4.0), 1.0)


def test_a_40cm_gross_error_gets_no_weight_and_is_flagged() -> None:
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 60.0, 2.0)
    y = 0.01 * t + rng.normal(0, 0.02, t.size)
    clean = estimate_kinematics(t, y)
    y[15] -= 0.40  # seed 002 sect. 5
    kin = estimate_kinematics(t, y)
    assert kin.outlier[15] and kin.outlier.sum() <= 2  # the 40 cm one and at most one 3.3-sigma noise point
    assert np.all(np.abs(kin.velocity - clean.velocity) < 0.5 * clean.velocity_sigma)
    edge = (t >= 30.0) & (t <= 60.0)  # the window of t = 44 days: the gross error at its edge
    plain = np.polyfit(t[edge], y[edge], 1)[0]
    assert abs(plain - 0.01) > 0.004 > 4 * abs(kin.velocity[22] - 0.01)


def test_given_sigmas_are_used_unless_the_residuals_refute_them() -> None:
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 30.0, 1.0)
    y = 0.005 * t + rng.normal(0, 0.02, t.size)
    honest = kinematics_at(t, y, 15.0, np.full(t.size, 0.02))
    expected = 0.02 / np.sqrt(np.sum((t - t.mean()) ** 2))  # the line's slope sigma with known noise
    assert honest.velocity_sigma_m_per_day == pytest.approx(expected, rel=0.05)
    optimistic = kinematics_at(t, y, 15.0, np.full(t.size, 0.002))  # 10x too small: the chi-square test says so
    assert optimistic.velocity_sigma_m_per_day is not None
    assert optimistic.velocity_sigma_m_per_day > 5 * 0.002 / np.sqrt(np.sum((t - t.mean()) ** 2))


def test_days_since() -> None:
    t0 = datetime(2026, 1, 1, tzinfo=UTC)
    np.testing.assert_allclose(days_since([t0, t0 + timedelta(hours=36)]), [0.0, 1.5])


def test_displacement_at_point_is_robust() -> None:
    rng = np.random.default_rng(2)
    start = np.column_stack([rng.uniform(-5, 5, 200), rng.uniform(-5, 5, 200), np.zeros(200)])
    delta = np.tile([0.2, -0.1, 0.05], (200, 1)) + rng.normal(0, 0.01, (200, 3))
    delta[:20] += 1.0  # 10 % mismatches
    pd = displacement_at(start, delta, (0.0, 0.0), 3.0)
    assert pd.count > 30
    np.testing.assert_allclose(pd.delta_m, [0.2, -0.1, 0.05], atol=0.01)
    assert all(0 < s < 0.01 for s in pd.sigma_m)
    assert np.isnan(displacement_at(start, delta, (50.0, 50.0), 1.0).magnitude_m)


def test_cubic_field_eq18_and_grid_medians() -> None:
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(0, 20, 400), rng.uniform(0, 20, 400), rng.uniform(0, 3, 400)])
    x, y, z = pts.T
    field = np.column_stack([0.1 + 0.01 * x - 0.0005 * x * y + 0.0001 * x**3 / 20, 0.02 * y - 0.001 * z**2,
                             -0.03 + 0.0 * x])
    noisy = field + rng.normal(0, 0.002, field.shape)
    noisy[:15] += 0.5
    cf = fit_cubic_field(pts, noisy)
    assert not cf.inliers[:15].any()
    np.testing.assert_allclose(cf.evaluate(pts[15:]), field[15:], atol=0.003)
    with pytest.raises(ValueError, match="at least"):
        fit_cubic_field(pts[:5], noisy[:5])
    g = grid_medians(pts, noisy, 0.0, 20.0, 2.0, (10, 10))
    assert g.components_m.shape == (3, 10, 10) and g.count.sum() == 400
    cell = g.count > 5
    assert np.nanmax(np.abs(g.components_m[2][cell] + 0.03)) < 0.01
    np.testing.assert_allclose(g.magnitude_m[cell], np.linalg.norm(g.components_m[:, cell], axis=0), atol=0.02)
