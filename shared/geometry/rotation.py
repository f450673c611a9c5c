"""Rotations: photogrammetric omega-phi-kappa <-> matrices, and OpenCV's camera frame.

Conventions (DESIGN.md "Frames and units"):
- World: projected CRS, metres, Z up.
- OpenCV camera frame: x right, y down, z forward (along the optical axis).
- Photogrammetric camera frame: x right, y up, z backwards.
- omega-phi-kappa (degrees at the edges, radians inside) define M = Rx(omega) Ry(phi) Rz(kappa), the rotation
  taking photogrammetric camera axes to world axes: X_world = M x_photo.
- R_cw (OpenCV camera -> world) = M diag(1, -1, -1); R_wc = R_cw.T maps world directions into the camera.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Mat3 = NDArray[np.float64]

PHOTO_TO_CV = np.diag([1.0, -1.0, -1.0])


def rx(angle_rad: float) -> Mat3:
    """Rotation by an angle about the x axis."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def ry(angle_rad: float) -> Mat3:
    """Rotation by an angle about the y axis."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rz(angle_rad: float) -> Mat3:
    """Rotation by an angle about the z axis."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def opk_to_matrix(omega_rad: float, phi_rad: float, kappa_rad: float) -> Mat3:
    """M = Rx(omega) Ry(phi) Rz(kappa)."""
    return rx(omega_rad) @ ry(phi_rad) @ rz(kappa_rad)


def matrix_to_opk(m: Mat3) -> tuple[float, float, float]:
    """Inverse of opk_to_matrix (phi in [-90, 90] degrees; gimbal lock at |phi| = 90 degrees)."""
    phi = math.asin(max(-1.0, min(1.0, float(m[0, 2]))))
    omega = math.atan2(-float(m[1, 2]), float(m[2, 2]))
    kappa = math.atan2(-float(m[0, 1]), float(m[0, 0]))
    return omega, phi, kappa


def opk_deg_to_r_cw(omega_deg: float, phi_deg: float, kappa_deg: float) -> Mat3:
    """OpenCV camera -> world rotation from omega-phi-kappa in degrees."""
    m = opk_to_matrix(math.radians(omega_deg), math.radians(phi_deg), math.radians(kappa_deg))
    return m @ PHOTO_TO_CV


def r_cw_to_opk_deg(r_cw: Mat3) -> tuple[float, float, float]:
    """omega-phi-kappa in degrees from an OpenCV camera -> world rotation."""
    omega, phi, kappa = matrix_to_opk(r_cw @ PHOTO_TO_CV)
    return math.degrees(omega), math.degrees(phi), math.degrees(kappa)


def look_at_r_cw(centre: NDArray[np.float64], target: NDArray[np.float64], roll_rad: float = 0.0) -> Mat3:
    """OpenCV camera -> world rotation for a camera at centre looking at target, image x horizontal."""
    forward = np.asarray(target, float) - np.asarray(centre, float)
    forward /= np.linalg.norm(forward)
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("camera looks straight up or down: look_at is undefined")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    r_cw = np.column_stack([right, down, forward])
    out: Mat3 = r_cw @ rz(roll_rad)
    return out


def small_rotation_cam(omega_rad: float, phi_rad: float, kappa_rad: float) -> Mat3:
    """A small rotation in the OpenCV camera frame: omega about x, phi about y, kappa about the optical axis."""
    return rx(omega_rad) @ ry(phi_rad) @ rz(kappa_rad)
