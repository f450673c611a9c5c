"""Both stations' orientations adjusted together from control points and tie points (a two-image bundle).

Resection gives each camera alone from its control points; with few of them, bunched together, the
relative orientation of the pair is weak and the rectified rows miss each other (Belvedere: a median row
error of 0.7 px between tied points). Tie points fix the relative orientation and let a control point be
left out as an independent check. Unknowns: 6 per camera and, per tie point, its inverse depth along the
left picture's ray (far points with nearly parallel rays stay well conditioned; the left observation is then
met exactly and the right one carries the residual). Observations: pixel positions weighted by their
standard deviations (a tie's right residual carries both pictures' errors: sqrt(2) x its sigma); soft-L1 loss
(2 sigma) so that a few false ties do not pull.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation

from shared.geometry.camera import Camera, Pose
from shared.geometry.intersection import intersect_rays

Array = NDArray[np.float64]


@dataclass(frozen=True)
class PairAdjustment:
    """Adjusted cameras, tie points in world coordinates and every observation's residual in pixels."""

    left: Camera
    right: Camera
    tie_xyz_m: Array = field(repr=False)  # (N, 3); NaN for ties left out (rays not meeting in front)
    tie_residual_px: Array = field(repr=False)  # (N,) in the right picture (the left one is met exactly)
    gcp_residual_px: Array = field(repr=False)  # (2, G, 2) left, right; NaN where a point is not observed
    converged: bool  # the solver met its tolerance within max_evaluations
    evaluations: int


def midpoint(left: Camera, right: Camera, uv_left: Array, uv_right: Array) -> Array:
    """World points (N, 3) closest to both pixels' rays (halfway between the rays' closest points)."""
    centres = np.stack([left.pose.centre_m, right.pose.centre_m])
    return intersect_rays(centres, np.stack([left.rays(np.asarray(uv_left, float)),
                                                   right.rays(np.asarray(uv_right, float))]))


def _sparsity(n_gcp_obs: tuple[int, int], n_ties: int) -> lil_matrix:
    """Which unknowns each residual depends on: its camera's 6 (a tie: both cameras) and its inverse depth."""
    g_l, g_r = n_gcp_obs
    base = 2 * (g_l + g_r)
    s = lil_matrix((base + 2 * n_ties, 12 + n_ties), dtype=np.int8)
    s[0:2 * g_l, 0:6] = 1
    s[2 * g_l:base, 6:12] = 1
    s[base:, 0:12] = 1
    for i in range(n_ties):
        s[base + 2 * i:base + 2 * i + 2, 12 + i] = 1
    return s


def adjust_pair(left: Camera, right: Camera, gcp_xyz_m: Array, gcp_left_px: Array, gcp_right_px: Array,
                tie_left_px: Array, tie_right_px: Array, gcp_sigma_px: float = 0.3,
                tie_sigma_px: float = 0.7, max_evaluations: int = 200) -> PairAdjustment:
    """Adjust both poses (starting from left, right) to control points (G, 3) and tie points (N, 2) x 2.

    gcp_left_px / gcp_right_px: (G, 2), NaN rows for points an image does not see. Needs at least 3 control
    points seen by both images (the datum: 7 degrees of freedom) and 5 tie points whose rays meet in front of
    both cameras (the others, e.g. near-parallel rays to distant peaks, are left out). Clean data converge in
    5-60 evaluations; with false ties among them the loss is slow to settle, so max_evaluations bounds the run
    (the command drops the ties beyond 3 sigma and adjusts again).
    """
    xyz = np.asarray(gcp_xyz_m, float)
    obs = [np.asarray(gcp_left_px, float), np.asarray(gcp_right_px, float)]
    seen = [np.isfinite(o).all(1) for o in obs]
    if int(np.count_nonzero(seen[0] & seen[1])) < 3:
        raise ValueError("the pair adjustment needs at least 3 control points seen in both images")
    ta_all, tb_all = np.asarray(tie_left_px, float), np.asarray(tie_right_px, float)
    if ta_all.shape != tb_all.shape:
        raise ValueError(f"tie points: {len(ta_all)} left and {len(tb_all)} right positions")
    with np.errstate(invalid="ignore"):
        p0_all = midpoint(left, right, ta_all, tb_all)
        depth_all = left.pose.world_to_camera(p0_all)[:, 2]
        front = (depth_all > 0) & (right.pose.world_to_camera(p0_all)[:, 2] > 0) & np.isfinite(p0_all).all(1)
    if int(front.sum()) < 5:
        raise ValueError(f"the pair adjustment needs at least 5 tie points whose rays meet in front of both "
                         f"cameras, got {int(front.sum())} of {len(ta_all)}: not a stereo pair of these orientations")
    ta, tb, depth0 = ta_all[front], tb_all[front], depth_all[front]
    tie_scale = tie_sigma_px * np.sqrt(2.0)
    offset = xyz.mean(0)  # projected CRS values (~5e6 m) would cost float precision
    models = (left.model, right.model)
    xy = left.model.pixels_to_normalised(ta)
    ray_cam = np.column_stack([xy, np.ones(len(xy))])  # left camera frame, z = 1

    def cameras(x: Array) -> tuple[Camera, Camera]:
        return tuple(Camera(models[k], Pose(x[6 * k + 3:6 * k + 6] + offset,  # type: ignore[return-value]
                                            Rotation.from_rotvec(x[6 * k:6 * k + 3]).as_matrix()))
                     for k in range(2))

    def ties_world(cam_l: Camera, inverse_depth: Array) -> Array:
        return np.asarray(cam_l.pose.centre_m + (ray_cam / inverse_depth[:, None]) @ cam_l.pose.r_cw.T, float)

    def residuals(x: Array) -> Array:
        cams = cameras(x)
        parts = [((cams[k].project(xyz[seen[k]]) - obs[k][seen[k]]) / gcp_sigma_px).ravel() for k in range(2)]
        parts.append(((cams[1].project(ties_world(cams[0], x[12:])) - tb) / tie_scale).ravel())
        # a point behind a camera: a large residual
        return np.asarray(np.nan_to_num(np.concatenate(parts), nan=1e3), float)

    x0 = np.concatenate([np.concatenate([Rotation.from_matrix(c.pose.r_cw).as_rotvec(), c.pose.centre_m - offset])
                         for c in (left, right)] + [1.0 / depth0])
    sol = least_squares(residuals, x0, jac_sparsity=_sparsity((int(seen[0].sum()), int(seen[1].sum())), len(ta)),
                        loss="soft_l1", f_scale=2.0, x_scale="jac", method="trf", max_nfev=max_evaluations)
    cl, cr = cameras(sol.x)
    pts = np.full((len(ta_all), 3), np.nan)
    pts[front] = ties_world(cl, sol.x[12:])
    tie_res = np.full(len(ta_all), np.nan)
    tie_res[front] = np.hypot(*(cr.project(pts[front]) - tb).T)
    gcp_res = np.stack([cl.project(xyz) - obs[0], cr.project(xyz) - obs[1]])
    return PairAdjustment(cl, cr, pts, tie_res, gcp_res, bool(sol.status > 0), int(sol.nfev))
