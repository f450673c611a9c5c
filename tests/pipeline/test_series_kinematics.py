"""The one velocity/acceleration estimator (issue #29 part 5): as precise as a plain line fit of the same window,
robust to gross errors, calibrated 1-sigma and 1.96-sigma bands, and "no estimate" with a reason on thin data."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from server.pipeline.series import estimate_kinematics, kinematics_at, window_of

WINDOW = 30.0
Truth = Callable[[np.ndarray], np.ndarray]


def camera_series(rng: np.random.Generator, outliers: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, Truth]:
    """An epoch every 2 days for 180 days with fog gaps and lost epochs, 2 cm noise, seasonal velocity.

    Returns times (days), observed and noise-free displacement (m) and the true velocity (m/day) as a function.
    """
    t = np.arange(0.0, 180.0, 2.0) + rng.uniform(-0.3, 0.3, 90)
    keep = rng.random(t.size) > 0.1
    for _ in range(int(rng.integers(1, 4))):
        g0 = rng.uniform(0, 170)
        keep &= ~((t > g0) & (t < g0 + rng.uniform(4, 14)))
    t = t[keep]
    v0, amp, period, phase = rng.uniform(0.002, 0.01), rng.uniform(0, 0.004), rng.uniform(90, 200), rng.uniform(0, 6.3)
    omega = 2 * np.pi / period
    clean = v0 * t - amp / omega * np.cos(omega * t + phase)
    y = clean + rng.normal(0, 0.02, t.size)
    if outliers:
        bad = rng.random(t.size) < 0.05
        y[bad] += rng.choice([-1.0, 1.0], int(bad.sum())) * rng.uniform(0.1, 0.5, int(bad.sum()))

    def velocity(tt: np.ndarray) -> np.ndarray:
        return np.asarray(v0 + amp * np.sin(omega * tt + phase))

    return t, y, clean, velocity


def plain_line(t: np.ndarray, y: np.ndarray, at: float) -> float:
    """np.polyfit slope over the same window."""
    lo, hi = window_of(t, at, WINDOW)
    sel = (t >= lo) & (t <= hi)
    return float(np.polyfit(t[sel] - at, y[sel], 1)[0])


@pytest.mark.parametrize("outliers", [False, True])
def test_error_no_worse_than_a_line_fit_and_bands_cover(outliers: bool) -> None:
    rng = np.random.default_rng(29 + outliers)
    err, err_line, z = [], [], []
    for _ in range(100):
        t, y, _, velocity = camera_series(rng, outliers)
        for target in (20.0, 50.0, 80.0, 110.0, 140.0):  # windows 30 days apart: independent samples
            at = float(t[np.argmin(np.abs(t - target))])
            est = kinematics_at(t, y, at, window_days=WINDOW)
            assert est.velocity_m_per_day is not None and est.velocity_sigma_m_per_day is not None, est.note
            truth = float(velocity(np.array(at)))
            err.append(est.velocity_m_per_day - truth)
            err_line.append(plain_line(t, y, at) - truth)
            z.append(err[-1] / est.velocity_sigma_m_per_day)
    rms, rms_line = float(np.sqrt(np.mean(np.square(err)))), float(np.sqrt(np.mean(np.square(err_line))))
    print(f"rms {rms * 1e3:.2f} line {rms_line * 1e3:.2f} mm/day, cover {np.mean(np.abs(z) <= 1.0):.3f} "
          f"{np.mean(np.abs(z) <= 1.96):.3f}")
    assert rms <= 1.02 * rms_line
    if outliers:
        assert rms < 0.6 * rms_line  # 5 % gross errors of 10-50 cm spoil the plain fit, not this one
    assert 0.63 <= np.mean(np.abs(z) <= 1.0) <= 0.73
    assert 0.90 <= np.mean(np.abs(z) <= 1.96) <= 1.0


def test_bands_cover_the_30_day_line_velocity_at_every_epoch() -> None:
    """Against the issue's reference (a 30-day line fit of the noise-free motion), at every epoch incl. the ends."""
    rng = np.random.default_rng(5)
    z = []
    for _ in range(10):
        t, y, clean, _ = camera_series(rng, True)
        kin = estimate_kinematics(t, y, window_days=WINDOW)
        ref = np.array([plain_line(t, clean, float(at)) for at in t])
        ok = np.isfinite(kin.velocity)
        assert ok.mean() > 0.9
        z += list((kin.velocity[ok] - ref[ok]) / kin.velocity_sigma[ok])
    print(f"cover {np.mean(np.abs(np.array(z)) <= 1.0):.3f} {np.mean(np.abs(np.array(z)) <= 1.96):.3f} n {len(z)}")
    assert 0.63 <= np.mean(np.abs(np.array(z)) <= 1.0) <= 0.73
    assert 0.90 <= np.mean(np.abs(np.array(z)) <= 1.96) <= 1.0
