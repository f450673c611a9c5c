"""Time series at virtual points: displacement per epoch, robust moving average, velocity and acceleration.

Seed 002 sect. 5: single photogrammetric values can carry gross errors (a 40 cm one against GB-InSAR) and
"should never be used individually"; a moving average on a short (weekly) interval removes them. Here the
moving average is a Hampel-type one: inside each centred window the values further than ``reject_k``
robust sigmas (NMAD, floored at ``floor_m``) from the window median are dropped before averaging, so one
gross error neither moves the average nor survives as a value. Velocity and acceleration come from a
weighted local quadratic fit in a centred window, with standard errors from the fit covariance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime

import numpy as np

from server.pipeline.dem_difference import NMAD_SCALE
from server.pipeline.grid import BoolArray, FloatArray

MEDIAN_SE = 1.2533  # standard error of a median = 1.2533 sigma / sqrt(n) for Gaussian data


@dataclass(frozen=True)
class PointDisplacement:
    """Displacement at one point from the vectors around it: components (3,), magnitude, sigma, count."""

    delta_m: tuple[float, float, float]
    magnitude_m: float
    sigma_m: tuple[float, float, float]
    count: int


def days_since(times: Sequence[datetime], origin: datetime | None = None) -> FloatArray:
    """Times as float days since origin (default: the first time)."""
    t0 = origin or times[0]
    return np.asarray([(t - t0).total_seconds() / 86400.0 for t in times], dtype=np.float64)


def displacement_at(start_m: FloatArray, delta_m: FloatArray, point_xy: tuple[float, float], radius_m: float,
                    min_vectors: int = 3) -> PointDisplacement:
    """Component-wise median of the vectors starting within radius_m of the point (horizontal distance)."""
    d = np.hypot(start_m[:, 0] - point_xy[0], start_m[:, 1] - point_xy[1]) if len(start_m) else np.zeros(0)
    sel = delta_m[d <= radius_m] if len(start_m) else np.zeros((0, 3))
    sel = sel[np.all(np.isfinite(sel), axis=1)]
    n = len(sel)
    if n < min_vectors:
        nan = math.nan
        return PointDisplacement((nan, nan, nan), nan, (nan, nan, nan), n)
    med = np.median(sel, axis=0)
    spread = NMAD_SCALE * np.median(np.abs(sel - med), axis=0)
    sig = MEDIAN_SE * spread / math.sqrt(n)
    return PointDisplacement((float(med[0]), float(med[1]), float(med[2])), float(np.linalg.norm(med)),
                             (float(sig[0]), float(sig[1]), float(sig[2])), n)


@dataclass(frozen=True)
class MovingAverage:
    """Smoothed values, their standard error, the number of values used, and the values rejected as gross."""

    value: FloatArray
    sigma: FloatArray
    used: FloatArray
    rejected: BoolArray


def robust_moving_average(t_days: FloatArray, values: FloatArray, window_days: float = 7.0,
                          reject_k: float = 3.0, floor_m: float = 0.02) -> MovingAverage:
    """Centred moving average over window_days that drops gross errors (see module docstring)."""
    n = len(values)
    out = np.full(n, np.nan)
    sig = np.full(n, np.nan)
    used = np.zeros(n)
    finite = np.isfinite(values)
    rejected = np.zeros(n, dtype=bool)
    half = window_days / 2.0
    for i in range(n):
        win = finite & (np.abs(t_days - t_days[i]) <= half)
        v = values[win]
        if v.size == 0:
            continue
        med = float(np.median(v))
        scale = max(NMAD_SCALE * float(np.median(np.abs(v - med))), floor_m)
        keep = np.abs(v - med) <= reject_k * scale
        if finite[i] and abs(values[i] - med) > reject_k * scale:
            rejected[i] = True
        good = v[keep]
        out[i] = float(good.mean())
        used[i] = good.size
        sig[i] = (float(good.std(ddof=1)) / math.sqrt(good.size)) if good.size > 1 else math.nan
    return MovingAverage(value=out, sigma=sig, used=used, rejected=rejected)


@dataclass(frozen=True)
class Kinematics:
    """Velocity (m/day) and acceleration (m/day^2) per time with standard errors (NaN where not estimable)."""

    velocity: FloatArray
    velocity_sigma: FloatArray
    acceleration: FloatArray
    acceleration_sigma: FloatArray


def velocity_acceleration(t_days: FloatArray, values: FloatArray, sigma: FloatArray | None = None,
                          window_days: float = 14.0, exclude: BoolArray | None = None) -> Kinematics:
    """Local weighted quadratic fit v(t) = a + b (t - ti) + c (t - ti)^2 in a centred window around each ti."""
    n = len(values)
    vel, vs, acc, acs = (np.full(n, np.nan) for _ in range(4))
    ok = np.isfinite(values) & np.isfinite(t_days)
    if exclude is not None:
        ok &= ~exclude
    w_all = np.ones(n) if sigma is None else 1.0 / np.maximum(np.where(np.isfinite(sigma), sigma, np.inf), 1e-6) ** 2
    half = window_days / 2.0
    for i in range(n):
        win = ok & (np.abs(t_days - t_days[i]) <= half)
        m = int(win.sum())
        if m < 3:
            continue
        dt = t_days[win] - t_days[i]
        degree = 2 if m >= 4 and np.ptp(dt) > 0 else 1
        if np.ptp(dt) <= 0:
            continue
        a = np.vander(dt, degree + 1, increasing=True)
        w = w_all[win]
        aw = a * w[:, None]
        normal = a.T @ aw
        try:
            cov = np.linalg.inv(normal)
        except np.linalg.LinAlgError:
            continue
        coef = cov @ (aw.T @ values[win])
        resid = values[win] - a @ coef
        dof = m - (degree + 1)
        chi2 = float(np.sum(w * resid**2) / dof) if dof > 0 else 1.0
        # unit weights: the scatter is the only noise estimate; with sigmas: never more confident than them
        cov = cov * (chi2 if sigma is None else max(chi2, 1.0))
        vel[i], vs[i] = coef[1], math.sqrt(cov[1, 1])
        if degree == 2:
            acc[i], acs[i] = 2 * coef[2], 2 * math.sqrt(cov[2, 2])
    return Kinematics(velocity=vel, velocity_sigma=vs, acceleration=acc, acceleration_sigma=acs)
