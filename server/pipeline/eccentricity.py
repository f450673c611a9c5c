"""Prism eccentricity (seed 002 eq. 1): X_p = X_0 + R e, with R the camera -> world rotation.

e is expressed in the OpenCV camera frame (x right, y down, z forward), the frame of site.toml's
`prism_eccentricity_m`; R is `Pose.r_cw`. Seed 002 estimates e from 7 calibration poses per box
(resection for X_0 and R, total station for X_p) and reports ~1 mm standard deviation per component.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from shared.geometry.camera import Pose

Array = NDArray[np.float64]


def prism_position(pose: Pose, eccentricity_m: Array) -> Array:
    """Where the prism is for a camera pose (eq. 1 forward)."""
    out: Array = np.asarray(pose.centre_m, float) + pose.r_cw @ np.asarray(eccentricity_m, float)
    return out


def centre_from_prism(prism_m: Array, r_cw: Array, eccentricity_m: Array) -> Array:
    """Projection centre from a total-station prism position and the attitude (eq. 1 solved for X_0)."""
    out: Array = np.asarray(prism_m, float) - np.asarray(r_cw, float) @ np.asarray(eccentricity_m, float)
    return out


@dataclass(frozen=True)
class EccentricityEstimate:
    """Mean eccentricity over poses, its per-component standard deviation and per-pose residuals."""

    eccentricity_m: Array
    sd_m: Array
    sd_mean_m: Array
    residuals_m: Array = field(repr=False)
    poses: int


def estimate_eccentricity(poses: list[Pose], prisms_m: list[Array]) -> EccentricityEstimate:
    """Least squares over poses: e = mean_i R_i^T (X_p,i - X_0,i) (each pose gives e directly)."""
    if len(poses) != len(prisms_m) or not poses:
        raise ValueError("one prism position per pose is needed, and at least one pose")
    each = np.array([p.r_cw.T @ (np.asarray(x, float) - p.centre_m) for p, x in zip(poses, prisms_m, strict=True)])
    e = each.mean(axis=0)
    n = len(each)
    sd = each.std(axis=0, ddof=1) if n > 1 else np.full(3, np.nan)
    return EccentricityEstimate(e, sd, sd / np.sqrt(n), each - e, n)
