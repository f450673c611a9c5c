"""Time series: robust moving average through a 40 cm gross error, velocity/acceleration with uncertainty,
point displacement from vectors, eq. 18 cubic field and grid medians."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

from server.pipeline.aggregate import fit_cubic_field, grid_medians
from server.pipeline.series import days_since, displacement_at, robust_moving_average, velocity_acceleration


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
    kin = velocity_acceleration(t, truth + rng.normal(0, 0.01, t.size), sig, window_days=30.0)
    mid = 45
    assert kin.velocity[mid] == pytest.approx(v0 + acc * t[mid], abs=3 * kin.velocity_sigma[mid])
    assert kin.acceleration[mid] == pytest.approx(acc, abs=3 * kin.acceleration_sigma[mid])
    assert 0 < kin.velocity_sigma[mid] < 0.001
    exact = velocity_acceleration(t, truth, None, window_days=30.0)
    np.testing.assert_allclose(exact.velocity[5:-5], v0 + acc * t[5:-5], atol=1e-9)
    few = velocity_acceleration(np.array([0.0, 1.0]), np.array([0.0, 1.0]))
    assert np.isnan(few.velocity).all()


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
