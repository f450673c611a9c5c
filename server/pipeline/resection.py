"""Space resection: a camera's exterior orientation from ground control points (world XYZ <-> image uv)."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.geometry.camera import Camera, CameraModel, Pose

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Resection:
    """Pose, which GCPs were kept, and every GCP's reprojection residual (u, v) in pixels."""

    pose: Pose
    inliers: NDArray[np.bool_] = field(repr=False)
    residuals_px: Array = field(repr=False)
    rms_px: float


def resect(world_m: Array, image_px: Array, model: CameraModel, rng: np.random.Generator | int = 0,
           threshold_px: float = 4.0) -> Resection:
    """RANSAC (P3P, or all points when only 4-5) then Levenberg-Marquardt on the inliers.

    World coordinates are centred first: projected CRS values (~5e6 m) would cost float precision.
    Residuals are reported for every point, outliers included, in distorted image pixels.
    """
    xyz = np.asarray(world_m, float)
    uv = np.asarray(image_px, float)
    n = len(xyz)
    if n < 4 or len(uv) != n:
        raise ValueError(f"resection needs at least 4 points with both world and image coordinates, got {n}")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    cv2.setRNGSeed(int(gen.integers(0, 2**31 - 1)))
    offset = xyz.mean(axis=0)
    obj = (xyz - offset).astype(np.float64)
    k, d = model.k_matrix, model.dist_coeffs
    if n >= 6:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, uv, k, d, iterationsCount=2000,
                                                 reprojectionError=threshold_px, confidence=0.999,
                                                 flags=cv2.SOLVEPNP_SQPNP)
        if not ok or inl is None:
            raise ValueError("resection failed: no consistent subset of control points")
        inliers = np.zeros(n, bool)
        inliers[inl.ravel().astype(np.intp)] = True
    else:
        ok, rvec, tvec = cv2.solvePnP(obj, uv, k, d, flags=cv2.SOLVEPNP_SQPNP)
        if not ok:
            raise ValueError("resection failed")
        inliers = np.ones(n, bool)
    rvec, tvec = cv2.solvePnPRefineLM(obj[inliers], uv[inliers], k, d, rvec, tvec,
                                      (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 200, 1e-12))
    r_wc, _ = cv2.Rodrigues(rvec)
    centre = -r_wc.T @ np.asarray(tvec, float).ravel() + offset
    pose = Pose(centre, np.asarray(r_wc.T, float))
    proj = Camera(model, pose).project(xyz)
    res = proj - uv
    if n >= 6:
        inliers = np.linalg.norm(res, axis=1) < threshold_px
    rms = float(np.sqrt(np.mean(np.sum(res[inliers] ** 2, axis=1)))) if inliers.any() else float("nan")
    return Resection(pose, inliers, res, rms)
