"""The slope-plane local frame (seed 000 eqs. 1-3, DESIGN.md "Frames and units").

A plane a(X-Xp) + b(Y-Yp) + c(Z-Zp) = 0 with unit normal N (eq. 1) defines the frame:
Ze = N oriented outwards (upwards, c > 0), Xe = Ze x up (eq. 2: horizontal, along strike),
Ye = Ze x Xe (eq. 3 written right-handed, so that Xe x Ye = Ze; Ye points down the dip).
Slope coordinates s = (u, v, w) of a world point X are s = A (X - O), with A's rows Xe, Ye, Ze.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class SlopeFrame:
    """Origin O (world metres) and axes (rows Xe, Ye, Ze of a 3x3 matrix, world components)."""

    origin_m: Array
    axes: Array = field(repr=False)

    @classmethod
    def from_normal(cls, normal: Array, origin_m: Array) -> SlopeFrame:
        """The frame of the plane through origin with the given normal (seed 000 eqs. 1-3)."""
        n = np.asarray(normal, float)
        n = n / np.linalg.norm(n)
        if n[2] < 0.0:
            n = -n
        xe = np.cross(n, UP)
        if np.linalg.norm(xe) < 1e-9:
            raise ValueError("the plane is horizontal: the slope frame's strike direction is undefined")
        xe /= np.linalg.norm(xe)
        ye = np.cross(n, xe)
        return cls(np.asarray(origin_m, float).copy(), np.vstack([xe, ye, n]))

    @classmethod
    def from_dip(cls, inclination_deg: float, facing_azimuth_deg: float, origin_m: Array) -> SlopeFrame:
        """The frame of a plane dipping by inclination_deg towards facing_azimuth_deg (clockwise from north)."""
        dip = math.radians(inclination_deg)
        az = math.radians(facing_azimuth_deg)
        normal = np.array([math.sin(dip) * math.sin(az), math.sin(dip) * math.cos(az), math.cos(dip)])
        return cls.from_normal(normal, origin_m)

    @classmethod
    def fit(cls, points_m: Array) -> SlopeFrame:
        """Least-squares plane through points (N, 3); origin at their centroid (the foot point, eq. 1)."""
        pts = np.asarray(points_m, float)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
            raise ValueError("fitting a slope plane needs at least 3 points as an (N, 3) array")
        centroid = pts.mean(axis=0)
        _, _, vt = np.linalg.svd(pts - centroid, full_matrices=False)
        return cls.from_normal(vt[2], centroid)

    @property
    def normal(self) -> Array:
        """Ze, the outward unit normal."""
        return np.asarray(self.axes[2], dtype=np.float64)

    @property
    def inclination_deg(self) -> float:
        """Angle between the plane and the horizontal."""
        return math.degrees(math.acos(max(-1.0, min(1.0, float(self.axes[2, 2])))))

    def to_slope(self, xyz_m: Array) -> Array:
        """World points (..., 3) to slope coordinates (u, v, w)."""
        out: Array = (np.asarray(xyz_m, float) - self.origin_m) @ self.axes.T
        return out

    def to_world(self, uvw_m: Array) -> Array:
        """Slope coordinates (..., 3) to world points."""
        out: Array = np.asarray(uvw_m, float) @ self.axes + self.origin_m
        return out

    def vectors_to_world(self, vec: Array) -> Array:
        """Slope-frame vectors (..., 3) to world vectors (no translation)."""
        out: Array = np.asarray(vec, float) @ self.axes
        return out

    def vectors_to_slope(self, vec: Array) -> Array:
        """World vectors (..., 3) to slope-frame vectors (no translation)."""
        out: Array = np.asarray(vec, float) @ self.axes.T
        return out
