"""Time series at virtual points: displacement per epoch, robust moving average, velocity and acceleration.

Seed 002 sect. 5: single photogrammetric values can carry gross errors (a 40 cm one against GB-InSAR) and
"should never be used individually"; a moving average on a short (weekly) interval removes them. Here the
moving average is a Hampel-type one: inside each centred window the values further than ``reject_k``
robust sigmas (NMAD, floored at ``floor_m``) from the window median are dropped before averaging, so one
gross error neither moves the average nor survives as a value. That average is for display: velocity and
acceleration come from the raw values (averaging first correlates them and makes the fit's errors lie, issue
#29 part 5), through one robust local fit, ``kinematics_at``, used by the products, the server's stored
series, the API and the alert rules.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from server.pipeline.dem_difference import NMAD_SCALE
from server.pipeline.grid import BoolArray, FloatArray

IndexArray = NDArray[np.int64]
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


DEFAULT_WINDOW_DAYS = 30.0  # issue #29: a 30-day line fit is the baseline the estimator must match
TUKEY_C = 4.685  # Tukey biweight tuning constant (95 % efficiency at Gaussian noise)
MIN_VELOCITY_POINTS = 3  # a line and one degree of freedom for its scatter
MIN_ACCELERATION_POINTS = 5  # a quadratic and two degrees of freedom
CHI2_LEVEL = 0.95  # global test of the given sigmas: scaled by the residuals only when they are refuted
BAND_Z = 1.281552  # the reported sigma makes the 1.28-sigma band a true 80 % one: between the 68 % and 95 % bands
REJECT_K = 4.0  # a gross error: a studentised residual beyond 4 sigma (0.006 % of Gaussian points)
MIN_REJECT_DOF = 3  # fewer residual degrees of freedom cannot tell a gross error from the noise
_IRLS_ITERATIONS = 30


@dataclass(frozen=True)
class KinematicsEstimate:
    """Velocity (m/day) and acceleration (m/day^2) at one time with 1-sigma errors; None where not estimable.

    ``note`` says why a quantity is missing (None when both are there); ``used`` counts the points of the window
    that entered the fit and ``outliers`` those rejected as gross errors; ``window`` is the window used (start
    and end, days on the series' time axis).
    """

    velocity_m_per_day: float | None
    velocity_sigma_m_per_day: float | None
    acceleration_m_per_day2: float | None
    acceleration_sigma_m_per_day2: float | None
    used: int
    outliers: int
    window: tuple[float, float]
    note: str | None = None


def window_of(t_days: FloatArray, at_days: float, window_days: float) -> tuple[float, float]:
    """A window of window_days centred on at_days, shifted to stay inside the data's time span at the ends."""
    tmin, tmax = float(np.min(t_days)), float(np.max(t_days))
    lo, hi = at_days - window_days / 2.0, at_days + window_days / 2.0
    if hi > tmax:
        lo, hi = lo - (hi - tmax), tmax
    if lo < tmin:
        lo, hi = tmin, min(tmax, hi + (tmin - lo))
    return min(lo, at_days), max(hi, at_days)


def _theil_sen(x: FloatArray, y: FloatArray) -> tuple[float, float]:
    """Median pairwise slope and median intercept: a start no gross error can move (breakdown 29 %)."""
    i, j = np.triu_indices(len(x), k=1)
    dx = x[j] - x[i]
    good = dx != 0
    slope = float(np.median((y[j] - y[i])[good] / dx[good])) if good.any() else 0.0
    return float(np.median(y - slope * x)), slope


@lru_cache(maxsize=256)
def _student_factor(dof: int) -> float:
    """t quantile over normal quantile at two-sided 80 %: widens a band whose scale comes from dof residuals."""
    from scipy.stats import t as student_t

    return float(student_t.ppf(0.9, dof)) / BAND_Z


@lru_cache(maxsize=256)
def _chi2_limit(dof: int) -> float:
    """The CHI2_LEVEL quantile of chi-square with dof degrees of freedom."""
    from scipy.stats import chi2 as chi2_dist

    return float(chi2_dist.ppf(CHI2_LEVEL, dof))


def _chi2_refutes(chi2: float, dof: int) -> bool:
    """True when the weighted residuals refute the given sigmas (global test at CHI2_LEVEL)."""
    return chi2 > _chi2_limit(dof)


_NO_INDEX: IndexArray = np.zeros(0, dtype=np.int64)


def _none(used: int, outliers: int, window: tuple[float, float], note: str) -> KinematicsEstimate:
    """No estimate, with the reason."""
    return KinematicsEstimate(None, None, None, None, used, outliers, window, note)


def _residual_scale(u: FloatArray, params: int, floor: float) -> float:
    """Noise scale of standardised residuals: NMAD, or the RMS of those within 3 scales if larger.

    The NMAD alone of 10-20 residuals is often half the true sigma, and a cut at TUKEY_C of it would reject good
    points; the RMS of the central residuals (dof-corrected, divided by 0.9866 for the truncation at 3 sigma)
    is nearly as precise as a plain RMS and still ignores gross errors.
    """
    scale = NMAD_SCALE * float(np.median(np.abs(u)))
    for _ in range(3):  # the core grows to 3 sigma of the scale it gives
        core = u[np.abs(u) <= 3.0 * scale]
        if core.size <= params:
            break
        scale = max(scale, math.sqrt(float(np.sum(core**2)) / (core.size - params)) / 0.9866)
    return max(scale, floor)


def _readmit(design: FloatArray, v: FloatArray, w: FloatArray, keep: BoolArray, floor: float) -> BoolArray:
    """The points within REJECT_K sigmas of a weighted fit of the kept ones (studentised residuals).

    The biweight's robust scale of 10-20 residuals is often half the true sigma and would reject good points;
    the RMS of the kept points' residuals is the precise scale once the gross errors are out.
    """
    if np.count_nonzero(keep) - design.shape[1] < MIN_REJECT_DOF:
        return keep
    a, wk = design[keep], w[keep]
    normal = a.T @ (a * wk[:, None])
    if np.linalg.cond(normal) > 1e12:
        return keep
    inv = np.linalg.inv(normal)
    coef = inv @ (a.T @ (wk * v[keep]))
    hat = np.einsum("ij,jk,ik->i", design, inv, design) * w
    u = (v - design @ coef) * np.sqrt(w)
    u = u / np.sqrt(np.where(keep, np.clip(1.0 - hat, 0.05, 1.0), 1.0 + hat))  # fitted / predicted variance
    dof = int(np.count_nonzero(keep)) - design.shape[1]
    scale = max(math.sqrt(float(np.sum(u[keep] ** 2)) / dof), floor)  # the kept points: the plain, efficient RMS
    if scale <= 0:
        return keep
    out: BoolArray = np.abs(u) <= REJECT_K * _student_factor(dof) * scale  # a scale from few points is loose
    return out


def _solve(x: FloatArray, w: FloatArray, degree: int) -> tuple[FloatArray, FloatArray] | None:
    """Design matrix and unscaled covariance of a weighted polynomial fit, or None when ill-determined."""
    design: FloatArray = np.vander(x, degree + 1, increasing=True)
    normal = design.T @ (design * w[:, None])
    if not np.all(np.isfinite(normal)) or np.linalg.cond(normal) > 1e12:
        return None
    cov = np.asarray(np.linalg.inv(normal), dtype=np.float64)
    if not np.all(np.isfinite(cov)) or np.any(np.diag(cov) <= 0):
        return None
    return design, cov


def _line_velocity(x: FloatArray, v: FloatArray, w: FloatArray, factor: float, vel_q: float, var_q: float,
                   half: float) -> tuple[float, float]:
    """The line's velocity over the window, its variance widened by the part of its bias the data show.

    The quadratic's slope at the evaluation time is unbiased for a smooth motion but noisy where the window is
    lopsided (at the ends, beside gaps: up to 4 times the line's sigma), so the velocity is the line's, which
    has the plain fit's precision. Against an acceleration the line lags: the difference d of the two slopes
    estimates that bias with variance var_q - var_l (nested fits, the line efficient without curvature), so
    d^2 - (var_q - var_l), when positive, is added to the line's variance (an unbiased estimate of bias^2).
    """
    solved = _solve(x, w, 1)
    if solved is None:
        return vel_q, var_q
    design, cov = solved
    coef = cov @ (design.T @ (w * v))
    vel_l, var_l = coef[1] / half, max(cov[1, 1] * factor, 0.0) / half**2
    d2, var_d = (vel_q - vel_l) ** 2, max(var_q - var_l, 0.0)
    return vel_l, var_l + max(d2 - var_d, 0.0)


def kinematics_at(t_days: FloatArray, values: FloatArray, at_days: float, sigma: FloatArray | None = None,
                  window_days: float = DEFAULT_WINDOW_DAYS) -> KinematicsEstimate:
    """Robust local fit of the values (m) around at_days (days): velocity, acceleration and their 1-sigma errors.

    The window (window_days) is centred on at_days and shifted inside the data at the ends, so the newest epoch
    is fitted on the last window_days. Gross errors (seed 002 sect. 5: a 40 cm one) are found by a quadratic
    (5 points or more; else a line) fitted by iterated reweighting with Tukey's biweight from a Theil-Sen start,
    then confirmed against a least-squares fit of the rest (studentised residual beyond REJECT_K). On the good
    points the velocity is the weighted line's slope (see _line_velocity) and the acceleration twice the
    quadratic's coefficient. The errors come from the fits' covariance: with per-point sigmas (m) as given
    unless the residuals refute them (chi-square test), without sigmas from the residual scatter, widened by the
    Student t factor so that the bands keep 68 % and 95 % with few points (BAND_Z).
    Never raises on thin or gappy data:
    gives no estimate with the reason (ValueError only for arrays of different shapes or a non-finite time or
    window).
    """
    return _fit(t_days, values, at_days, sigma, window_days)[0]


def _fit(t_days: FloatArray, values: FloatArray, at_days: float, sigma: FloatArray | None,
         window_days: float) -> tuple[KinematicsEstimate, IndexArray]:
    """kinematics_at, and the indices of the window's points rejected as gross errors."""
    t = np.asarray(t_days, dtype=np.float64)
    y = np.asarray(values, dtype=np.float64)
    s = None if sigma is None else np.asarray(sigma, dtype=np.float64)
    if t.shape != y.shape or (s is not None and s.shape != y.shape):
        raise ValueError(f"times {t.shape}, values {y.shape} and sigmas {None if s is None else s.shape} differ")
    if not (math.isfinite(at_days) and math.isfinite(window_days) and window_days > 0):
        raise ValueError(f"need a finite time and a positive window, got at {at_days} days, window {window_days}")
    ok = np.isfinite(t) & np.isfinite(y)
    if s is not None:
        ok &= np.isfinite(s) & (s > 0)
    if not ok.any():
        return _none(0, 0, (at_days, at_days), "no finite values"), _NO_INDEX
    lo, hi = window_of(t[ok], at_days, window_days)
    win = ok & (t >= lo) & (t <= hi)
    index = np.flatnonzero(win)
    rejected = _NO_INDEX
    m = int(win.sum())
    window = (lo, hi)
    if m < MIN_VELOCITY_POINTS:
        thin = f"{m} point(s) in the {window_days:g}-day window; need {MIN_VELOCITY_POINTS}"
        return _none(m, 0, window, thin), rejected
    half = window_days / 2.0
    x = (t[win] - at_days) / half  # dimensionless, |x| <= 2: a well-conditioned design
    v = y[win]
    w_prior = np.ones(m) if s is None else 1.0 / s[win] ** 2
    if np.ptp(x) * half < 1e-6:
        return _none(m, 0, window, f"the window's {m} points share one time"), rejected
    a0, b0 = _theil_sen(x, v)
    resid = v - (a0 + b0 * x)
    u = resid * np.sqrt(w_prior)
    scale = _residual_scale(u - np.median(u), 2, 1.0 if s is not None else 0.0)  # given sigmas: the noise floor
    degree = 2 if m >= MIN_ACCELERATION_POINTS else 1
    design = np.vander(x, degree + 1, increasing=True)
    inlier = np.ones(m, dtype=bool)
    if scale > 0 and m - (degree + 1) >= MIN_REJECT_DOF:
        for _ in range(_IRLS_ITERATIONS):
            z = u / (TUKEY_C * scale)
            w = w_prior * np.where(np.abs(z) < 1.0, (1.0 - z**2) ** 2, 0.0)
            if np.count_nonzero(w) <= degree + 1:
                break
            coef_i = np.linalg.lstsq(design * np.sqrt(w)[:, None], v * np.sqrt(w), rcond=None)[0]
            u_new = (v - design @ coef_i) * np.sqrt(w_prior)
            if float(np.max(np.abs(u_new - u))) <= 1e-6 * scale:
                u = u_new
                break
            u = u_new
        inlier = np.abs(u) <= TUKEY_C * scale
        for _ in range(3):  # re-admit what a least-squares fit of the kept points does not refute
            again = _readmit(design, v, w_prior, inlier, 1.0 if s is not None else 0.0)
            if np.array_equal(again, inlier):
                break
            inlier = again
        rejected = index[~inlier]
    n_in = int(inlier.sum())
    outliers = m - n_in
    if n_in < MIN_VELOCITY_POINTS:
        return _none(n_in, outliers, window, f"{n_in} point(s) left in the {window_days:g}-day window after "
                                              f"{outliers} gross error(s); need {MIN_VELOCITY_POINTS}"), rejected
    degree = 2 if n_in >= MIN_ACCELERATION_POINTS else 1
    xi, vi, wi = x[inlier], v[inlier], w_prior[inlier]
    if np.ptp(xi) * half < 1e-6:
        return _none(n_in, outliers, window, f"the window's {n_in} good points share one time"), rejected
    solved = _solve(xi, wi, degree) or (_solve(xi, wi, 1) if degree == 2 else None)
    if solved is None:
        return _none(n_in, outliers, window, "the window's times do not determine a fit"), rejected
    design, cov = solved
    degree = design.shape[1] - 1
    coef = cov @ (design.T @ (wi * vi))
    dof = n_in - (degree + 1)
    chi2 = float(np.sum(wi * (vi - design @ coef) ** 2))
    if s is None:
        factor = chi2 / dof * _student_factor(dof) ** 2
    else:
        factor = chi2 / dof if _chi2_refutes(chi2, dof) else 1.0
        if factor != 1.0:
            factor *= _student_factor(dof) ** 2
    cov = cov * factor
    note: str | None = None
    acc = acc_sig = None
    vel, var = coef[1] / half, max(cov[1, 1], 0.0) / half**2
    if degree == 2:
        acc, acc_sig = 2.0 * coef[2] / half**2, 2.0 * math.sqrt(max(cov[2, 2], 0.0)) / half**2
        vel, var = _line_velocity(xi, vi, wi, factor, vel, var, half)
    else:
        note = (f"acceleration: {n_in} good point(s) at {len(np.unique(xi))} time(s) in the {window_days:g}-day "
                f"window; need {MIN_ACCELERATION_POINTS} at 3 times")
    vel_sig = math.sqrt(var)
    return KinematicsEstimate(float(vel), float(vel_sig), None if acc is None else float(acc),
                              None if acc_sig is None else float(acc_sig), n_in, outliers, window, note), rejected


@dataclass(frozen=True)
class Kinematics:
    """kinematics_at at every time of a series: arrays (NaN where not estimable), notes, gross-error flags."""

    velocity: FloatArray
    velocity_sigma: FloatArray
    acceleration: FloatArray
    acceleration_sigma: FloatArray
    outlier: BoolArray
    notes: tuple[str | None, ...]


def estimate_kinematics(t_days: FloatArray, values: FloatArray, sigma: FloatArray | None = None,
                        window_days: float = DEFAULT_WINDOW_DAYS) -> Kinematics:
    """Velocity and acceleration with 1-sigma errors at each time of the series (see kinematics_at)."""
    t = np.asarray(t_days, dtype=np.float64)
    n = len(t)
    vel, vs, acc, acs = (np.full(n, np.nan) for _ in range(4))
    outlier = np.zeros(n, dtype=bool)
    notes: list[str | None] = []
    for i in range(n):
        if not math.isfinite(float(t[i])):
            notes.append("no time")
            continue
        e, rejected = _fit(t, values, float(t[i]), sigma, window_days)
        outlier[i] = bool(np.isin(i, rejected))
        if e.velocity_m_per_day is not None and e.velocity_sigma_m_per_day is not None:
            vel[i], vs[i] = e.velocity_m_per_day, e.velocity_sigma_m_per_day
        if e.acceleration_m_per_day2 is not None and e.acceleration_sigma_m_per_day2 is not None:
            acc[i], acs[i] = e.acceleration_m_per_day2, e.acceleration_sigma_m_per_day2
        notes.append(e.note)
    return Kinematics(velocity=vel, velocity_sigma=vs, acceleration=acc, acceleration_sigma=acs,
                      outlier=outlier, notes=tuple(notes))
