"""Attitude-error study (seed 002 sect. 3.2, Table 1): Monte Carlo of box rotations through forward intersection.

For each draw, every perturbed camera gets an independent Gaussian attitude error (omega, phi, kappa) applied
in its own camera frame (omega about image x, phi about image y, kappa about the optical axis: the
`small_rotation_cam` convention that `stabilise` reports in). The image rays of the true points are kept and
re-intersected with the perturbed attitudes; the coordinate changes (East = world X, North = Y, Height = Z)
give Table 1's statistics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from shared.geometry.intersection import intersect_rays
from shared.geometry.rotation import look_at_r_cw, opk_deg_to_r_cw, r_cw_to_opk_deg, small_rotation_cam

Array = NDArray[np.float64]
Perturb = Literal["both", "left", "right", "same"]
Axes = Literal["camera", "world-opk"]
AXES = ("east", "north", "height")

# seed 002 Table 1: distance -> (RMS, max, min, % |err| < 10 cm) per axis, metres
SEED_002_TABLE_1: dict[str, dict[int, tuple[float, float, float, float]]] = {
    "east": {480: (0.04, 0.14, -0.14, 98), 552: (0.05, 0.14, -0.15, 96), 604: (0.05, 0.15, -0.16, 93),
             643: (0.07, 0.19, -0.20, 87), 695: (0.08, 0.24, -0.25, 79)},
    "north": {480: (0.02, 0.07, -0.07, 100), 552: (0.04, 0.11, -0.10, 100), 604: (0.05, 0.14, -0.13, 98),
              643: (0.05, 0.14, -0.13, 97), 695: (0.06, 0.16, -0.16, 93)},
    "height": {480: (0.01, 0.03, -0.03, 100), 552: (0.01, 0.04, -0.05, 100), 604: (0.02, 0.06, -0.08, 100),
               643: (0.03, 0.07, -0.09, 100), 695: (0.03, 0.09, -0.12, 100)},
}
SEED_002_SIGMA_DEG = (0.004, 0.0022, 0.007)


@dataclass(frozen=True)
class StudyGeometry:
    """Two camera centres and attitudes (R_cw, OpenCV) and the virtual points, world metres."""

    centres: Array = field(repr=False)
    r_cw: Array = field(repr=False)
    points: Array = field(repr=False)
    distances_m: tuple[float, ...]


def saxe_geometry(distances_m: tuple[float, ...] = (480.0, 552.0, 604.0, 643.0, 695.0),
                  baseline_m: float = 150.0, right_height_m: float = -10.0, view_azimuth_deg: float = 60.0,
                  elevation_deg: tuple[float, ...] = (10.0, 11.0, 12.0, 13.0, 14.0),
                  lateral_m: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)) -> StudyGeometry:
    """The Mont de la Saxe set-up as far as seed 002 gives it (assumptions marked in the defaults).

    Given by the paper: boxes ~150 m apart, the second slightly lower; five points from 480 m to ~700 m;
    slightly convergent cameras. Assumed: the right box 10 m lower; the mean viewing azimuth (60 deg from
    north) and the points' elevation angles above the boxes (10-14 deg), both chosen by a grid search
    against Table 1 (bench/attitude_table1.py); points on the mean viewing line, distances from the
    baseline midpoint, both cameras aimed at the points' centroid.
    """
    az = math.radians(view_azimuth_deg)
    view_h = np.array([math.sin(az), math.cos(az), 0.0])
    across = np.array([math.cos(az), -math.sin(az), 0.0])  # to the right of the viewing direction
    left = -0.5 * baseline_m * across
    right = 0.5 * baseline_m * across + np.array([0.0, 0.0, right_height_m])
    mid = 0.5 * (left + right)
    pts = []
    for d, el, lat in zip(distances_m, elevation_deg, lateral_m, strict=True):
        e = math.radians(el)
        pts.append(mid + d * (math.cos(e) * view_h + math.sin(e) * np.array([0.0, 0.0, 1.0])) + lat * across)
    points = np.array(pts)
    target = points.mean(axis=0)
    centres = np.array([left, right])
    r_cw = np.array([look_at_r_cw(c, target) for c in centres])
    return StudyGeometry(centres, r_cw, points, tuple(float(d) for d in distances_m))


def monte_carlo(geometry: StudyGeometry, sigma_deg: tuple[float, float, float], n_draws: int,
                rng: np.random.Generator | int, perturb: Perturb = "both", axes: Axes = "camera") -> Array:
    """Coordinate errors (n_draws, points, 3) from Gaussian attitude errors of the cameras.

    perturb: "both" draws an independent triplet per camera, "same" adds one triplet to both cameras,
    "left"/"right" perturb one camera only.
    axes "camera": errors are small rotations about the image axes (tilt, pan, roll); "world-opk": errors
    are added to the world omega-phi-kappa of each camera (seed 002: "added to the known initial camera
    orientations"), whose physical axes depend on the viewing direction.
    """
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    c, r_cw, x = geometry.centres, geometry.r_cw, geometry.points
    b_cam = np.einsum("kji,knj->kni", r_cw, x[None] - c[:, None])  # true rays in each camera frame
    which = {"both": (0, 1), "same": (0, 1), "left": (0,), "right": (1,)}[perturb]
    sig = np.radians(np.asarray(sigma_deg, float))
    out = np.empty((n_draws, len(x), 3))
    for i in range(n_draws):
        dirs = np.empty_like(b_cam)
        shared_draw = gen.normal(0.0, sig) if perturb == "same" else None
        for k in range(len(c)):
            r = r_cw[k]
            if k in which:
                o, p, q = gen.normal(0.0, sig) if shared_draw is None else shared_draw
                if axes == "camera":
                    r = r @ small_rotation_cam(float(o), float(p), float(q))
                else:
                    w0, p0, k0 = r_cw_to_opk_deg(r)
                    r = opk_deg_to_r_cw(w0 + math.degrees(o), p0 + math.degrees(p), k0 + math.degrees(q))
            dirs[k] = b_cam[k] @ r.T
        out[i] = intersect_rays(c, dirs) - x
    return out


def table_statistics(errors: Array, distances_m: tuple[float, ...], tolerance_m: float = 0.10,
                     ) -> dict[str, dict[int, tuple[float, float, float, float]]]:
    """Table 1's columns per axis and point: RMS, max, min, % of |error| < tolerance."""
    out: dict[str, dict[int, tuple[float, float, float, float]]] = {}
    for a, name in enumerate(AXES):
        rows = {}
        for j, d in enumerate(distances_m):
            e = errors[:, j, a]
            rows[round(d)] = (float(np.sqrt(np.mean(e * e))), float(e.max()), float(e.min()),
                              float(100.0 * np.mean(np.abs(e) < tolerance_m)))
        out[name] = rows
    return out


def compare_with_seed(stats: dict[str, dict[int, tuple[float, float, float, float]]]) -> dict[str, Any]:
    """Differences from seed 002 Table 1 (ours - paper) where the distances coincide."""
    rms_diff: list[float] = []
    pct_diff: list[float] = []
    for axis, rows in SEED_002_TABLE_1.items():
        for d, (rms, _, _, pct) in rows.items():
            if d in stats.get(axis, {}):
                ours = stats[axis][d]
                rms_diff.append(ours[0] - rms)
                pct_diff.append(ours[3] - pct)
    if not rms_diff:
        return {"cells": 0}
    r = np.array(rms_diff)
    p = np.array(pct_diff)
    return {"cells": len(r), "rms_diff_max_abs_m": float(np.abs(r).max()),
            "rms_diff_rms_m": float(np.sqrt(np.mean(r * r))), "pct_diff_max_abs": float(np.abs(p).max())}


def geometry_from_cameras(centres: Array, r_cw: Array, distances_m: tuple[float, ...]) -> StudyGeometry:
    """Points at given distances from the baseline midpoint along the cameras' mean optical axis."""
    axis = r_cw[0][:, 2] + r_cw[1][:, 2]
    axis = axis / np.linalg.norm(axis)
    mid = centres.mean(axis=0)
    pts = np.array([mid + d * axis for d in distances_m])
    return StudyGeometry(np.asarray(centres, float), np.asarray(r_cw, float), pts,
                         tuple(float(d) for d in distances_m))
