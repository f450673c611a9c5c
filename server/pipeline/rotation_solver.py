"""Rotation-only camera motion from bearing vectors: minimal 2-point solver, Kabsch, RANSAC, refinement.

The model is seed 002 eq. 4 with K1 = K2: x_ref = K R K^-1 x_img, i.e. b_ref = R b_img for unit bearings.
The 4-DoF variant lets the principal distance of the image change by a factor (1 + focal_scale):
x_ref = K_ref R K_img^-1 x_img with K_img = K_ref diag(s, s, 1) about the principal point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

Array = NDArray[np.float64]


def _unit(v: Array) -> Array:
    """Normalise vectors along the last axis."""
    out: Array = np.asarray(v / np.linalg.norm(v, axis=-1, keepdims=True), dtype=np.float64)
    return out


def rotvec_to_matrix(w: Array) -> Array:
    """Rodrigues: rotation vector (3,) to a 3x3 rotation matrix."""
    theta = float(np.linalg.norm(w))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-12:
        first: Array = np.eye(3) + k
        return first
    kn = k / theta
    out: Array = np.eye(3) + np.sin(theta) * kn + (1.0 - np.cos(theta)) * (kn @ kn)
    return out


def kabsch(b_img: Array, b_ref: Array, weights: Array | None = None) -> Array:
    """Least-squares rotation R minimising sum w |b_ref - R b_img|^2 (Kabsch/Horn, SVD with det fix)."""
    w = np.ones(len(b_img)) if weights is None else np.asarray(weights, float)
    h = (b_ref * w[:, None]).T @ b_img
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    out: Array = u @ np.diag([1.0, 1.0, d]) @ vt
    return out


def two_point_rotations(a1: Array, a2: Array, b1: Array, b2: Array) -> Array:
    """Minimal solver, vectorised: rotations (M, 3, 3) taking image bearings a1, a2 (M, 3) onto b1, b2.

    Symmetric triad: each frame is built on the bisector of its two bearings so that the angular mismatch
    between the pairs is shared equally (the closed-form 2-point Kabsch solution).
    """

    def frame(p: Array, q: Array) -> Array:
        e1 = _unit(p + q)
        e2 = _unit(p - q)
        e3 = np.cross(e1, e2)
        return np.stack([e1, e2, e3], axis=-1)

    fa = frame(_unit(a1), _unit(a2))
    fb = frame(_unit(b1), _unit(b2))
    out: Array = fb @ np.transpose(fa, (0, 2, 1))
    return out


@dataclass(frozen=True)
class RansacResult:
    """Best hypothesis, its inlier mask and how many hypotheses were tried."""

    rotation: Array
    inliers: NDArray[np.bool_]
    iterations: int


def angular_residuals(rotations: Array, b_img: Array, b_ref: Array) -> Array:
    """Chord distance |b_ref - R b_img| for rotations (M, 3, 3) and N bearings: (M, N)."""
    pred = np.einsum("mij,nj->mni", rotations, b_img)
    out: Array = np.linalg.norm(pred - b_ref[None], axis=-1)
    return out


def ransac_rotation(
    b_img: Array,
    b_ref: Array,
    threshold_rad: float,
    rng: np.random.Generator,
    confidence: float = 0.9999,
    max_iterations: int = 5000,
    batch: int = 256,
) -> RansacResult:
    """RANSAC over the 2-point rotation solver, adaptive stopping; MSAC scoring (truncated squared error)."""
    n = len(b_img)
    if n < 2:
        raise ValueError("at least two correspondences are needed for a rotation")
    best_cost = np.inf
    best_r = np.eye(3)
    tried = 0
    needed = max_iterations
    t2 = threshold_rad * threshold_rad
    while tried < min(needed, max_iterations):
        m = min(batch, max_iterations - tried)
        i = rng.integers(0, n, m)
        j = rng.integers(0, n - 1, m)
        j = np.where(j >= i, j + 1, j)
        # discard near-degenerate pairs (bearings almost parallel)
        ok = np.linalg.norm(np.cross(b_img[i], b_img[j]), axis=-1) > 1e-6
        i, j = i[ok], j[ok]
        tried += m
        if len(i) == 0:
            continue
        rots = two_point_rotations(b_img[i], b_img[j], b_ref[i], b_ref[j])
        res2 = angular_residuals(rots, b_img, b_ref) ** 2
        cost = np.minimum(res2, t2).sum(axis=1)
        k = int(np.argmin(cost))
        if cost[k] < best_cost:
            best_cost = float(cost[k])
            best_r = rots[k]
            w = float((res2[k] < t2).mean())
            if w >= 1.0:
                needed = tried
            elif w > 0.0:
                needed = int(np.ceil(np.log(1.0 - confidence) / np.log(1.0 - w * w)))
    res = angular_residuals(best_r[None], b_img, b_ref)[0]
    return RansacResult(best_r, res < threshold_rad, tried)


def project_bearings(b: Array, fx: float, fy: float, cx: float, cy: float) -> Array:
    """Bearings (N, 3) to undistorted pixels (N, 2) with a pinhole K."""
    z = b[:, 2]
    return np.stack([fx * b[:, 0] / z + cx, fy * b[:, 1] / z + cy], axis=-1)


@dataclass(frozen=True)
class Refinement:
    """Least-squares rotation (and focal scale) with its covariance and pixel residuals."""

    rotation: Array
    focal_scale: float
    covariance: Array
    residuals_px: Array


def refine_rotation(
    xy_img: Array,
    uv_ref: Array,
    k_ref: Array,
    r0: Array,
    estimate_focal: bool = False,
) -> Refinement:
    """Gauss-Newton on reference-pixel residuals of x_ref = K R K_img^-1 x_img over all given inliers.

    xy_img are normalised undistorted image coordinates (N, 2) computed with the reference K; uv_ref are
    undistorted reference pixels (N, 2). With estimate_focal the image coordinates are divided by (1 + s),
    i.e. the image was taken with principal distance f (1 + s) (the 4-DoF model of seed 002 sect. 3.3).
    The covariance (rotation vector in radians [, s]) is the inverse normal matrix times the residual variance.
    """
    fx, fy, cx, cy = float(k_ref[0, 0]), float(k_ref[1, 1]), float(k_ref[0, 2]), float(k_ref[1, 2])
    n_par = 4 if estimate_focal else 3

    def model(p: Array) -> Array:
        s = p[3] if estimate_focal else 0.0
        b = np.column_stack([xy_img / (1.0 + s), np.ones(len(xy_img))])
        r = rotvec_to_matrix(p[:3]) @ r0
        return project_bearings(b @ r.T, fx, fy, cx, cy)

    def fun(p: Array) -> Array:
        out: Array = (model(p) - uv_ref).ravel()
        return out

    sol = least_squares(fun, np.zeros(n_par), method="lm", x_scale=np.full(n_par, 1e-4), xtol=1e-15,
                        ftol=1e-15, gtol=1e-15)
    res = sol.fun.reshape(-1, 2)
    dof = max(1, res.size - n_par)
    sigma2 = float((res**2).sum() / dof)
    jtj = sol.jac.T @ sol.jac
    try:
        cov = np.linalg.inv(jtj) * sigma2
    except np.linalg.LinAlgError:
        cov = np.full((n_par, n_par), np.inf)
    rot = rotvec_to_matrix(sol.x[:3]) @ r0
    return Refinement(rot, float(sol.x[3]) if estimate_focal else 0.0, cov, res)
