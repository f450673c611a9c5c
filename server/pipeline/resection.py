"""Space resection: a camera's exterior orientation from ground control points (world XYZ <-> image uv).

Model: the collinearity equations with the calibrated lens, x_cam = R_cw^T (X - C), uv = K dist(x/z, y/z).
Unknowns: the attitude (a small rotation delta about the camera axes, R_cw <- R_cw exp([delta]x)) and the centre C;
with a surveyed centre either C is held fixed (3 unknowns) or it enters as 3 extra observations C = C0 with sigma:
seed 002's pseudo-observation X_p = X_0 + R e (eq. 1) with the prism's eccentricity e already applied (C0 from
`eccentricity.centre_from_prism`). Least squares by Levenberg-Marquardt on image
residuals weighted by 1 / sigma_px; covariance sigma0^2 (J^T W J)^-1, sigma0 a posteriori when there is
redundancy, else the a-priori 1.

Outliers: with few points (<= SMALL_N) every subset is tried, dropping 0, 1, 2... points, and a subset counts only
if it is itself checkable (redundancy >= 2) and all its residuals are within the threshold; when two different
point sets are each consistent, or no checkable subset is, the resection is refused rather than guessed. With more
points, RANSAC (P3P via SQPnP, or two-point attitudes with a surveyed centre). Limit: with 4 points and a free
centre, a gross error on an isolated point (one far from the others) can be absorbed by the pose and not show in
any residual; a surveyed centre (`fix_centre_m`) adds the redundancy that exposes it.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from server.pipeline.rotation_solver import kabsch
from shared.geometry.camera import CameraModel, Pose
from shared.geometry.rotation import r_cw_to_opk_deg

Array = NDArray[np.float64]
CentreMode = Literal["free", "fixed", "weighted"]
SMALL_N = 7  # up to this many points every subset is tried (C(7, 3) = 35 fits at most per size)
MIN_CHECK_REDUNDANCY = 2  # a subset with fewer redundant observations fits any error: it cannot vouch for itself
PARAMETERS = ("omega_deg", "phi_deg", "kappa_deg", "x_m", "y_m", "z_m")


class ResectionError(ValueError):
    """No trustworthy pose: too few points, no or several consistent subsets, or a non-finite result."""


@dataclass(frozen=True)
class Resection:
    """Pose, which GCPs were kept, every GCP's reprojection residual (u, v) in pixels, and the pose's precision.

    residuals_px are NaN for a point behind the camera. rms_px is over the inliers, rms_all_px over every point
    that projects. covariance is 6 x 6 in PARAMETERS order (deg, m); zero rows and columns for a fixed centre.
    """

    pose: Pose
    inliers: NDArray[np.bool_] = field(repr=False)
    residuals_px: Array = field(repr=False)
    rms_px: float
    rms_all_px: float = float("nan")
    covariance: Array = field(default_factory=lambda: np.full((6, 6), np.nan), repr=False)
    sigma0_px: float = float("nan")
    redundancy: int = 0
    centre_mode: CentreMode = "free"
    threshold_px: float = 4.0
    method: str = ""

    @property
    def sigmas(self) -> dict[str, float]:
        """Standard deviations of omega, phi, kappa (deg) and of the centre X, Y, Z (m)."""
        sd = np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))
        return {name: float(v) for name, v in zip(PARAMETERS, sd, strict=True)}


@dataclass(frozen=True)
class _Problem:
    xyz: Array  # world points minus offset
    uv: Array
    model: CameraModel
    sigma_px: float
    mode: CentreMode
    centre0: Array | None  # prior centre minus offset
    centre_sigma_m: float

    def n_params(self) -> int:
        return 3 if self.mode == "fixed" else 6

    def redundancy(self, m: int) -> int:
        return 2 * m + (3 if self.mode == "weighted" else 0) - self.n_params()


@dataclass(frozen=True)
class _Fit:
    r_cw: Array
    centre: Array
    residuals: Array  # (n, 2) all points, NaN behind the camera
    covariance: Array  # 6 x 6 over (delta rad, centre m)
    sigma0: float
    redundancy: int


def _project(p: _Problem, r_cw: Array, centre: Array, xyz: Array) -> Array:
    pc = (xyz - centre) @ r_cw
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = pc[:, :2] / np.where(z > 1e-9, z, np.nan)[:, None]
    return p.model.normalised_to_pixels(xy)


def _rot(delta: Array) -> Array:
    r, _ = cv2.Rodrigues(np.asarray(delta, float).reshape(3, 1))
    out: Array = np.asarray(r, float)
    return out


def _state(r_cw: Array, centre: Array, x: Array, mode: CentreMode) -> tuple[Array, Array]:
    r = r_cw @ _rot(x[:3])
    c = centre if mode == "fixed" else centre + x[3:6]
    return r, c


def _whitened(p: _Problem, r_cw: Array, centre: Array, sel: NDArray[np.bool_]) -> Array:
    res = ((_project(p, r_cw, centre, p.xyz[sel]) - p.uv[sel]) / p.sigma_px).ravel()
    if p.mode == "weighted":
        assert p.centre0 is not None
        res = np.concatenate([res, (centre - p.centre0) / p.centre_sigma_m])
    return res


def _jacobian(p: _Problem, r_cw: Array, centre: Array, sel: NDArray[np.bool_]) -> Array:
    """Central differences of the whitened residuals, every perturbed pose projected in one vectorised call."""
    k = p.n_params()
    steps = np.array([1e-7] * 3 + [1e-4] * 3)[:k]
    rots, cents = [], []
    for i in range(k):
        for sign in (1.0, -1.0):
            dx = np.zeros(k)
            dx[i] = sign * steps[i]
            r, c = _state(r_cw, centre, dx, p.mode)
            rots.append(r)
            cents.append(c)
    rr, cc = np.stack(rots), np.stack(cents)  # (2k, 3, 3), (2k, 3)
    pc = np.einsum("nj,sjk->snk", p.xyz[sel], rr) - np.einsum("sj,sjk->sk", cc, rr)[:, None, :]
    z = pc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = pc[..., :2] / np.where(z > 1e-9, z, np.nan)[..., None]
    res = ((p.model.normalised_to_pixels(xy) - p.uv[sel]) / p.sigma_px).reshape(2 * k, -1)
    if p.mode == "weighted":
        assert p.centre0 is not None
        res = np.hstack([res, (cc - p.centre0) / p.centre_sigma_m])
    out: Array = ((res[0::2] - res[1::2]) / (2.0 * steps[:, None])).T
    return out


def _refine(p: _Problem, r_cw: Array, centre: Array, sel: NDArray[np.bool_]) -> _Fit | None:
    """Levenberg-Marquardt on the selected points; None when it cannot give a finite pose in front of them."""
    r = _whitened(p, r_cw, centre, sel)
    if not np.all(np.isfinite(r)):
        return None
    cost = float(r @ r)
    lam = 1e-3
    for _ in range(100):
        j = _jacobian(p, r_cw, centre, sel)
        if not np.all(np.isfinite(j)):
            return None
        a = j.T @ j
        g = j.T @ r
        done = False
        while lam < 1e12:
            try:
                dx: Array = np.asarray(np.linalg.solve(a + lam * np.diag(np.diag(a) + 1e-12), -g), float)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            r_new, c_new = _state(r_cw, centre, dx, p.mode)
            res_new = _whitened(p, r_new, c_new, sel)
            if np.all(np.isfinite(res_new)) and float(res_new @ res_new) <= cost:
                small = np.abs(dx[:3]).max() < 1e-11 and (len(dx) == 3 or np.abs(dx[3:]).max() < 1e-8)
                r_cw, centre, r, cost = r_new, c_new, res_new, float(res_new @ res_new)
                lam = max(lam / 10.0, 1e-9)
                done = small
                break
            lam *= 10.0
        else:
            break
        if done:
            break
    j = _jacobian(p, r_cw, centre, sel)
    red = p.redundancy(int(sel.sum()))
    sigma0 = math.sqrt(cost / red) if red > 0 else 1.0
    cov6 = np.zeros((6, 6))
    try:
        inv = np.linalg.inv(j.T @ j)
    except np.linalg.LinAlgError:
        inv = np.full((p.n_params(), p.n_params()), np.inf)
    k = p.n_params()
    cov6[:k, :k] = inv * sigma0**2
    res_all = _project(p, r_cw, centre, p.xyz) - p.uv
    if not (np.all(np.isfinite(r_cw)) and np.all(np.isfinite(centre)) and np.all(np.isfinite(res_all[sel]))):
        return None
    return _Fit(r_cw, centre, res_all, cov6, sigma0, red)


def _bearings(model: CameraModel, uv: Array) -> Array:
    b = np.column_stack([model.pixels_to_normalised(uv), np.ones(len(uv))])
    out: Array = b / np.linalg.norm(b, axis=1, keepdims=True)
    return out


def _attitude(p: _Problem, centre: Array, sel: NDArray[np.bool_]) -> Array:
    """R_cw from bearings seen from a known centre (Kabsch: world directions = R_cw camera bearings)."""
    w = p.xyz[sel] - centre
    w = w / np.linalg.norm(w, axis=1, keepdims=True)
    return kabsch(_bearings(p.model, p.uv[sel]), w)


def _start(p: _Problem, sel: NDArray[np.bool_]) -> list[tuple[Array, Array]]:
    """Starting poses for a subset: SQPnP, EPnP and P3P (free centre) or the attitude from the surveyed centre."""
    if p.mode != "free":
        assert p.centre0 is not None
        return [(_attitude(p, p.centre0, sel), p.centre0.copy())]
    obj, img = p.xyz[sel], p.uv[sel]
    k, d = p.model.k_matrix, p.model.dist_coeffs
    attempts: list[tuple[Array, Array, int]] = [(obj, img, cv2.SOLVEPNP_SQPNP)]
    if len(obj) >= 4:
        attempts += [(obj, img, cv2.SOLVEPNP_EPNP), (obj, img, cv2.SOLVEPNP_ITERATIVE)]
    # AP3P on a few 4-point sets, every solution it returns: SQPnP alone can land on a mirrored pose 160 deg off
    for quad in list(itertools.combinations(range(len(obj)), 4))[:4] if len(obj) <= SMALL_N else []:
        attempts.append((obj[list(quad)], img[list(quad)], cv2.SOLVEPNP_AP3P))
    out = []
    for o, u, flag in attempts:
        try:
            ok, rvecs, tvecs, _ = cv2.solvePnPGeneric(o, u, k, d, flags=flag)
        except cv2.error:  # degenerate points (coincident, collinear): no start from this solver
            continue
        for rv, tv in zip(rvecs if ok else [], tvecs if ok else [], strict=True):
            r_wc = _rot(np.asarray(rv, float).ravel())
            centre = -r_wc.T @ np.asarray(tv, float).ravel()
            if np.all(np.isfinite(centre)) and np.all(np.isfinite(r_wc)):
                out.append((r_wc.T, centre))
    return out


def _distinct(starts: list[tuple[Array, Array]], scale_m: float) -> list[tuple[Array, Array]]:
    """Starts that differ from every earlier one by > 0.5 deg or > 1 % of the points' distance (LM joins them)."""
    out: list[tuple[Array, Array]] = []
    for r, c in starts:
        if all(np.degrees(np.arccos(np.clip((np.trace(r.T @ r2) - 1) / 2, -1, 1))) > 0.5
               or np.linalg.norm(c - c2) > 0.01 * scale_m for r2, c2 in out):
            out.append((r, c))
    return out


def _fit_subset(p: _Problem, sel: NDArray[np.bool_]) -> _Fit | None:
    best: _Fit | None = None
    starts = _start(p, sel)
    if len(starts) > 1:
        scale = float(np.median(np.linalg.norm(p.xyz[sel] - starts[0][1], axis=1)))
        starts = _distinct(starts, scale)
    for r0, c0 in starts:
        f = _refine(p, r0, c0, sel)
        if f is not None and (best is None or _cost(f, sel) < _cost(best, sel)):
            best = f
    return best


def _cost(f: _Fit, sel: NDArray[np.bool_]) -> float:
    return float(np.sum(f.residuals[sel] ** 2))


def _norms(res: Array) -> Array:
    out: Array = np.linalg.norm(res, axis=1)
    return out


def _within(res: Array, threshold_px: float) -> NDArray[np.bool_]:
    n = _norms(res)
    out: NDArray[np.bool_] = np.isfinite(n) & (n < threshold_px)
    return out


def _describe(res: Array, labels: list[str]) -> str:
    return ", ".join(f"{lab} {v:.1f}" if math.isfinite(v) else f"{lab} behind the camera"
                     for lab, v in zip(labels, _norms(res), strict=True))


def _score(f: _Fit, threshold_px: float) -> tuple[int, float]:
    """More points within the threshold first, then the lower RMS over them."""
    inl = _within(f.residuals, threshold_px)
    return int(inl.sum()), -float(np.sqrt(np.mean(_norms(f.residuals[inl]) ** 2)))


def _disagree(a: _Fit, b: _Fit, threshold_px: float) -> bool:
    """Whether two poses put some control point more than the threshold apart in the image."""
    d = _norms(a.residuals - b.residuals)
    return bool(not np.all(np.isfinite(d)) or d.max() > threshold_px)


def _search_small(p: _Problem, threshold_px: float, labels: list[str]) -> tuple[_Fit, NDArray[np.bool_], str]:
    """Drop 0, 1, 2... points until a checkable subset fits within the threshold; refuse ambiguity."""
    n = len(p.xyz)
    everything = np.ones(n, bool)
    whole = _fit_subset(p, everything)
    if whole is not None and _within(whole.residuals, threshold_px).all():
        return whole, everything, "all points"
    for drop in range(1, n):
        size = n - drop
        if size < 2 or p.redundancy(size) < MIN_CHECK_REDUNDANCY:
            break
        found: list[tuple[NDArray[np.bool_], _Fit]] = []
        for keep in itertools.combinations(range(n), size):
            sel = np.zeros(n, bool)
            sel[list(keep)] = True
            f = _fit_subset(p, sel)
            if f is not None and _within(f.residuals[sel], threshold_px).all():
                found.append((sel, f))
        if not found:
            continue
        found.sort(key=lambda item: _score(item[1], threshold_px), reverse=True)
        best_sel, best = found[0]
        # consistent subsets whose poses agree (every point within the threshold) tell the same story; one that
        # puts some point elsewhere is a rival explanation, and then the data cannot say which point is wrong
        rivals = [s_ for s_, f in found[1:] if _disagree(f, best, threshold_px)]
        if rivals:
            sets = "; ".join("without " + ", ".join(lab for i, lab in enumerate(labels) if not s_[i])
                             for s_ in [best_sel, *rivals[:3]])
            raise ResectionError(
                f"control points are ambiguous at --threshold-px {threshold_px:g}: subsets with different poses "
                f"are each consistent ({sets}), so the wrong point cannot be told; check those points or add "
                "control")
        inl = _within(best.residuals, threshold_px)
        if not np.array_equal(inl, best_sel):  # points the subset's pose also explains join it
            refit = _fit_subset(p, inl)
            if refit is not None and _within(refit.residuals[inl], threshold_px).all():
                return refit, inl, f"leave-{drop}-out"
        return best, best_sel, f"leave-{drop}-out"
    shown = _describe(whole.residuals, labels) if whole is not None else "no finite pose through all points"
    why = ""
    if p.redundancy(n - 1) < MIN_CHECK_REDUNDANCY:
        why = (f"; {n} points with a {'free' if p.mode == 'free' else 'surveyed'} centre leave too few redundant "
               "observations to tell which point is wrong (add control points or give --fix-centre)")
    raise ResectionError(f"no consistent subset of control points at --threshold-px {threshold_px:g}: "
                         f"residuals of the fit through all points (px): {shown}{why}")


def _search_ransac(p: _Problem, threshold_px: float, labels: list[str],
                   gen: np.random.Generator) -> tuple[_Fit, NDArray[np.bool_], str]:
    """RANSAC hypotheses (SQPnP, or 2-point attitudes from the surveyed centre), then refinement on the inliers."""
    n = len(p.xyz)
    best: NDArray[np.bool_] | None = None
    if p.mode == "free":
        cv2.setRNGSeed(int(gen.integers(0, 2**31 - 1)))
        ok, _, _, inl = cv2.solvePnPRansac(p.xyz, p.uv, p.model.k_matrix, p.model.dist_coeffs, iterationsCount=2000,
                                           reprojectionError=threshold_px, confidence=0.999, flags=cv2.SOLVEPNP_SQPNP)
        if ok and inl is not None:
            best = np.zeros(n, bool)
            best[inl.ravel().astype(np.intp)] = True
    else:
        assert p.centre0 is not None
        pairs = list(itertools.combinations(range(n), 2))
        if len(pairs) > 2000:
            pairs = [(int(a), int(b)) for a, b in (gen.choice(n, 2, replace=False) for _ in range(2000))]
        for i, j in pairs:
            sel = np.zeros(n, bool)
            sel[[i, j]] = True
            r = _attitude(p, p.centre0, sel)
            got = _within(_project(p, r, p.centre0, p.xyz) - p.uv, threshold_px)
            if best is None or got.sum() > best.sum():
                best = got
    fit = None
    for _ in range(5):  # refine on the inliers, re-select with the refined pose
        if best is None or best.sum() < 3:
            break
        fit = _fit_subset(p, best)
        if fit is None:
            break
        new = _within(fit.residuals, threshold_px)
        if np.array_equal(new, best):
            break
        best = new
    if fit is None or best is None or best.sum() < 3 or not _within(fit.residuals[best], threshold_px).all():
        whole = _fit_subset(p, np.ones(n, bool))
        shown = _describe(whole.residuals, labels) if whole is not None else "no finite pose through all points"
        raise ResectionError(f"no consistent subset of control points at --threshold-px {threshold_px:g}: "
                             f"residuals of the fit through all points (px): {shown}")
    return fit, best, "ransac"


def _opk_covariance(r_cw: Array, cov6: Array) -> Array:
    """Propagate the covariance of the small rotation (rad) to omega, phi, kappa (deg) by a numerical Jacobian."""
    jac = np.zeros((3, 3))
    h = 1e-7
    for i in range(3):
        d = np.zeros(3)
        d[i] = h
        diff = np.array(r_cw_to_opk_deg(r_cw @ _rot(d))) - np.array(r_cw_to_opk_deg(r_cw @ _rot(-d)))
        jac[:, i] = ((diff + 180.0) % 360.0 - 180.0) / (2 * h)
    a = np.eye(6)
    a[:3, :3] = jac
    out: Array = a @ cov6 @ a.T
    return out


def resect(world_m: Array, image_px: Array, model: CameraModel, rng: np.random.Generator | int = 0,
           threshold_px: float = 4.0, *, fix_centre_m: Array | None = None, centre_sigma_m: float | None = None,
           sigma_px: float = 1.0, labels: list[str] | None = None) -> Resection:
    """Exterior orientation from control points; see the module docstring.

    fix_centre_m: the surveyed projection centre (world m); with centre_sigma_m it is weighted by that sigma (m),
    without it held fixed and only the attitude is solved. sigma_px: a-priori image measurement sigma, which sets
    the weight of the centre against the image points. World coordinates are centred first: projected CRS values
    (~5e6 m) would cost float precision. Residuals are reported for every point, outliers included, in distorted
    image pixels. Raises ResectionError when the result would not be trustworthy or not finite.
    """
    xyz = np.asarray(world_m, float)
    uv = np.asarray(image_px, float)
    n = len(xyz)
    mode: CentreMode = "free" if fix_centre_m is None else ("fixed" if centre_sigma_m is None else "weighted")
    need = 4 if mode == "free" else 2
    if n < need or len(uv) != n:
        raise ResectionError(f"resection with a {'free' if mode == 'free' else 'surveyed'} centre needs at least "
                             f"{need} points with both world and image coordinates, got {n}")
    if not (np.all(np.isfinite(xyz)) and np.all(np.isfinite(uv))):
        raise ResectionError("control point coordinates must be finite numbers")
    if not (math.isfinite(threshold_px) and threshold_px > 0):
        raise ResectionError(f"threshold {threshold_px} px: expected a positive number")
    if not (math.isfinite(sigma_px) and sigma_px > 0):
        raise ResectionError(f"image sigma {sigma_px} px: expected a positive number")
    if centre_sigma_m is not None and not (math.isfinite(centre_sigma_m) and centre_sigma_m > 0):
        raise ResectionError(f"centre sigma {centre_sigma_m} m: expected a positive number")
    names = labels if labels is not None else [str(i) for i in range(n)]
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    offset = xyz.mean(axis=0)
    centre0 = None
    if fix_centre_m is not None:
        c = np.asarray(fix_centre_m, float).ravel()
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ResectionError(f"surveyed centre {fix_centre_m}: expected three finite coordinates X Y Z (m)")
        centre0 = c - offset
    p = _Problem(xyz - offset, uv, model, sigma_px, mode, centre0, centre_sigma_m or 0.0)
    if n <= SMALL_N:
        fit, inliers, method = _search_small(p, threshold_px, names)
    else:
        fit, inliers, method = _search_ransac(p, threshold_px, names, gen)
    pose = Pose(fit.centre + offset, fit.r_cw)
    cov = _opk_covariance(fit.r_cw, fit.covariance)
    norms = _norms(fit.residuals)
    finite = np.isfinite(norms)
    rms_in = float(np.sqrt(np.mean(norms[inliers] ** 2)))
    rms_all = float(np.sqrt(np.mean(norms[finite] ** 2))) if finite.any() else float("nan")
    if not (np.all(np.isfinite(pose.centre_m)) and np.all(np.isfinite(pose.r_cw)) and math.isfinite(rms_in)
            and np.all(np.isfinite(cov))):
        raise ResectionError("resection gave a non-finite pose or covariance (degenerate control geometry?): "
                             f"residuals (px) {_describe(fit.residuals, names)}")
    return Resection(pose, inliers, fit.residuals, rms_in, rms_all, cov, fit.sigma0, fit.redundancy, mode,
                     threshold_px, method)
