"""Point-to-plane ICP on stable ground: a 3D shift, plus a small rotation where the data support it.

Minimises sum_i w_i ((R p_i + t - q_i) . n_i)^2 over the source points p_i, their nearest target points q_i
and the target normals n_i, with R linearised as I + [omega]x in each step (Chen & Medioni 1992; the
point-to-plane form of seed 001 sect. 3.6's ICP-Matching). Pairs further than ``max_distance_m`` or beyond
``trim_k`` robust sigmas of the residuals are dropped. The rotation is estimated only when the
normals constrain it: the smallest eigenvalue of the rotation block of the normal matrix, relative to the
largest, must exceed ``min_rotation_conditioning``; otherwise only the translation is solved.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from server.pipeline.grid import FloatArray, GridGeometry
from server.pipeline.vector_outliers import median_test

NMAD_K = 1.4826


@dataclass(frozen=True)
class IcpParams:
    """ICP settings."""

    max_iterations: int = 30
    tolerance_m: float = 1e-5
    max_distance_m: float = 1.0
    trim_k: float = 3.0
    estimate_rotation: bool = True
    min_rotation_conditioning: float = 1e-4
    min_pairs: int = 50


@dataclass(frozen=True)
class IcpFit:
    """Rigid transform x' = R x + t (about ``centre``) that brings the source onto the target."""

    rotation: tuple[tuple[float, ...], ...]
    translation_m: tuple[float, float, float]
    centre_m: tuple[float, float, float]
    rotation_estimated: bool
    iterations: int
    converged: bool
    pairs: int
    rms_before_m: float
    rms_after_m: float
    sigma_translation_m: tuple[float, float, float]

    def apply(self, points: FloatArray) -> FloatArray:
        """Transform (N, 3) source points."""
        r = np.asarray(self.rotation)
        c = np.asarray(self.centre_m)
        return np.asarray((points - c) @ r.T + c + np.asarray(self.translation_m), dtype=np.float64)

    def rotation_deg(self) -> tuple[float, float, float]:
        """Small-angle rotation about x, y, z in degrees."""
        r = np.asarray(self.rotation)
        return (math.degrees(r[2, 1] - r[1, 2]) / 2, math.degrees(r[0, 2] - r[2, 0]) / 2,
                math.degrees(r[1, 0] - r[0, 1]) / 2)


class IcpError(ValueError):
    """Too few pairs for ICP (no overlap or no stable ground)."""


def _skew_rotation(omega: FloatArray) -> FloatArray:
    """Rotation matrix for a rotation vector (Rodrigues)."""
    theta = float(np.linalg.norm(omega))
    if theta < 1e-15:
        return np.eye(3)
    k = omega / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.asarray(np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * kx @ kx, dtype=np.float64)


def icp_point_to_plane(source: FloatArray, target: FloatArray, target_normals: FloatArray,
                       params: IcpParams | None = None) -> IcpFit:
    """Fit the rigid transform of source (N, 3) onto target (M, 3) with unit target normals (M, 3)."""
    p = params or IcpParams()
    if len(source) < p.min_pairs or len(target) < p.min_pairs:
        raise IcpError(f"too few points for ICP: {len(source)} source, {len(target)} target")
    centre = source.mean(axis=0)
    src = source - centre
    tgt = target - centre
    tree = cKDTree(tgt)
    rot = np.eye(3)
    trans = np.zeros(3)
    rms_before = math.nan
    converged = False
    use_rotation = p.estimate_rotation
    pairs = 0
    rms = math.nan
    cov = np.full((6, 6), np.nan)
    last: tuple[FloatArray, FloatArray, FloatArray, FloatArray, int, int] | None = None
    iterations = 0
    for iterations in range(1, p.max_iterations + 1):
        moved = src @ rot.T + trans
        dist, idx = tree.query(moved, distance_upper_bound=p.max_distance_m)
        ok = np.isfinite(dist)
        if np.count_nonzero(ok) < p.min_pairs:
            raise IcpError(f"only {int(np.count_nonzero(ok))} point pairs within {p.max_distance_m} m")
        n = target_normals[idx[ok]]
        q = tgt[idx[ok]]
        m = moved[ok]
        r = np.einsum("ij,ij->i", m - q, n)
        med = float(np.median(r))
        spread = NMAD_K * float(np.median(np.abs(r - med)))
        keep = np.abs(r - med) <= max(p.trim_k * spread, 1e-9)
        if np.count_nonzero(keep) < p.min_pairs:
            keep = np.ones_like(keep)
        m, n, r = m[keep], n[keep], r[keep]
        pairs = len(r)
        rms = float(math.sqrt(float(np.mean(r * r))))
        if iterations == 1:
            rms_before = rms
        if use_rotation:  # the rotation columns (m x n) only when the rotation is estimated
            a = np.hstack([np.cross(m, n), n])
            ata = a.T @ a
            rot_block = np.linalg.eigvalsh(ata[:3, :3])
            if rot_block[0] < p.min_rotation_conditioning * max(rot_block[-1], 1e-30):
                use_rotation = False
        if use_rotation:
            x = np.linalg.solve(ata, -a.T @ r)
            omega, dt = x[:3], x[3:]
            dof = 6
            design = a
        else:
            at = n
            x = np.linalg.lstsq(at, -r, rcond=None)[0]
            omega, dt = np.zeros(3), x
            ata = np.zeros((6, 6))
            ata[3:, 3:] = at.T @ at
            dof = 3
            design = at
        d_rot = _skew_rotation(omega)
        rot = d_rot @ rot
        trans = d_rot @ trans + dt
        last = (design, r, x, ata, dof, pairs)  # the covariance is the last step's: computed once, below
        if float(np.linalg.norm(dt)) < p.tolerance_m and float(np.linalg.norm(omega)) < p.tolerance_m * 1e-2:
            converged = True
            break
    if last is not None:
        design, r, x, ata, dof, n_pairs = last
        resid_var = float(np.sum((r + design @ x) ** 2) / max(n_pairs - dof, 1))
        sub = ata[6 - dof:, 6 - dof:]
        cov = np.full((6, 6), np.nan)
        cov[6 - dof:, 6 - dof:] = resid_var * np.linalg.pinv(sub)  # pinv: flat ground leaves x, y free
    moved = src @ rot.T + trans
    dist, idx = tree.query(moved, distance_upper_bound=p.max_distance_m)
    ok = np.isfinite(dist)
    r_after = np.einsum("ij,ij->i", moved[ok] - tgt[idx[ok]], target_normals[idx[ok]])
    med = float(np.median(r_after))
    spread = NMAD_K * float(np.median(np.abs(r_after - med)))
    inl = np.abs(r_after - med) <= max(p.trim_k * spread, 1e-9)
    rms_after = float(math.sqrt(float(np.mean(r_after[inl] ** 2)))) if inl.any() else rms
    # translation about the source centroid: x' = R (x - c) + c + t
    sig = np.sqrt(np.diag(cov)[3:])
    return IcpFit(rotation=tuple(tuple(float(v) for v in row) for row in rot),
                  translation_m=(float(trans[0]), float(trans[1]), float(trans[2])),
                  centre_m=(float(centre[0]), float(centre[1]), float(centre[2])),
                  rotation_estimated=use_rotation, iterations=iterations, converged=converged, pairs=pairs,
                  rms_before_m=rms_before, rms_after_m=rms_after,
                  sigma_translation_m=(float(sig[0]), float(sig[1]), float(sig[2])))


def grid_to_points(height: FloatArray, geometry: GridGeometry, region: NDArray[np.bool_] | None = None,
                   ) -> tuple[FloatArray, FloatArray]:
    """Cell centres (x, y, h) in metres of a projected grid's finite cells, with unit surface normals."""
    pts, normals, _, _ = grid_points_indexed(height, geometry, region)
    return pts, normals


def grid_points_indexed(height: FloatArray, geometry: GridGeometry, region: NDArray[np.bool_] | None = None,
                        ) -> tuple[FloatArray, FloatArray, NDArray[np.int64], NDArray[np.int64]]:
    """Like grid_to_points, plus the (row, col) of every point."""
    a, b, c, d, e, f = geometry.transform
    mx, my = geometry.metres_per_unit()
    rows, cols = np.nonzero(np.isfinite(height) & (region if region is not None else True))
    x = (a * (cols + 0.5) + b * (rows + 0.5) + c) * mx
    y = (d * (cols + 0.5) + e * (rows + 0.5) + f) * my
    grads = np.gradient(np.asarray(height, dtype=np.float64))
    g_row, g_col = np.asarray(grads[0]), np.asarray(grads[1])
    # gradient in world x/y: solve the 2x2 transform (pixel -> metres) for d h / d x, d h / d y
    jac = np.array([[a * mx, b * mx], [d * my, e * my]])
    inv = np.linalg.inv(jac)
    gc, gr = g_col[rows, cols], g_row[rows, cols]
    hx = gc * inv[0, 0] + gr * inv[1, 0]
    hy = gc * inv[0, 1] + gr * inv[1, 1]
    normals = np.column_stack([-hx, -hy, np.ones_like(hx)])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    pts = np.column_stack([x, y, height[rows, cols]])
    good = np.all(np.isfinite(normals), axis=1)
    return (np.asarray(pts[good], dtype=np.float64), np.asarray(normals[good], dtype=np.float64),
            rows[good].astype(np.int64), cols[good].astype(np.int64))


@dataclass(frozen=True)
class VoxelIcpParams:
    """Seed 001 sect. 3.6 ICP-Matching: one vector per voxel of changed ground."""

    voxel_m: float = 10.0  # the seed's 10 x 10 x 10 m voxels
    min_changed_fraction: float = 0.2  # voxels mostly stable give a null vector, not information
    min_points: int = 200  # a plane-fit needs far fewer, but a rough-surface lock needs texture in 3D
    max_distance_m: float = 1.0  # above the largest move between epochs (pairs beyond are not the same ground)
    # the normalised median test (vector_outliers.py) against the adjacent voxels (within 1.5 voxels), as the
    # area matcher's field: a voxel locked on the wrong ground disagrees with all its neighbours. eps 5 cm: the
    # voxel fits' own scatter. Full-res twin, saxe epoch 2: one voxel 2.28 m off (fit RMS 0.23 m) took the
    # > 0.5 m bin to 21.9 cm RMS; with the test 3 of 157 vectors dropped, 5.4 cm over all; epoch 1 keeps all 146
    median_test: float | None = 2.0
    median_test_eps_m: float = 0.05


def _voxel_fit(source: FloatArray, target: FloatArray, normals: FloatArray, params: IcpParams,
               candidates: NDArray[np.int64] | None = None) -> IcpFit:
    """icp_point_to_plane of one voxel's points against the target points near them only.

    Pairs lie within max_distance_m of a moved source point, so the target points beyond the source's box
    grown by the shift plus max_distance_m never take part: the fit runs against the points (among
    candidates, in their order, when given) within a margin of 3 x max_distance_m (a k-d tree of a voxel's
    neighbourhood, not of the whole surface, per voxel), and again against all of them when its shift came
    closer than max_distance_m to that margin.
    """
    margin = 3.0 * params.max_distance_m
    lo, hi = source.min(axis=0) - margin, source.max(axis=0) + margin
    pool = np.arange(len(target)) if candidates is None else candidates
    sub = target[pool]
    near = pool[np.all((sub >= lo) & (sub <= hi), axis=1)]
    fit = icp_point_to_plane(source, target[near], normals[near], params)
    if float(np.max(np.abs(fit.translation_m))) + params.max_distance_m >= margin:
        fit = icp_point_to_plane(source, target, normals, params)
    return fit


def _voxel_groups(keys: NDArray[np.int64]) -> dict[tuple[int, int], NDArray[np.int64]]:
    """Indices (ascending) of the points in each voxel key."""
    if len(keys) == 0:
        return {}
    order = np.lexsort((keys[:, 1], keys[:, 0]))
    k = keys[order]
    cut = np.flatnonzero(np.any(k[1:] != k[:-1], axis=1)) + 1
    bounds = np.concatenate([[0], cut, [len(k)]])
    return {(int(k[a, 0]), int(k[a, 1])): np.sort(order[a:b]) for a, b in itertools.pairwise(bounds)}


def voxel_icp_vectors(ref_points: FloatArray, ref_normals: FloatArray, ref_changed: NDArray[np.bool_],
                      epoch_points: FloatArray, params: VoxelIcpParams | None = None,
                      ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(start (N, 3), end (N, 3), rms (N,)) of per-voxel point-to-plane ICP translations, later -> earlier."""
    p = params or VoxelIcpParams()
    if len(ref_points) == 0 or len(epoch_points) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
    key_r = np.floor(ref_points[:, :2] / p.voxel_m).astype(np.int64)
    key_e = np.floor(epoch_points[:, :2] / p.voxel_m).astype(np.int64)
    starts, ends, rms = [], [], []
    groups_r, groups_e = _voxel_groups(key_r), _voxel_groups(key_e)
    empty = np.zeros(0, dtype=np.int64)
    near_ok = 3.0 * p.max_distance_m <= p.voxel_m  # the fit's margin stays inside the 3 x 3 voxels around
    for kx, ky in {(int(a), int(b)) for a, b in key_r[ref_changed]}:
        in_r = groups_r.get((kx, ky), empty)
        if len(in_r) < p.min_points or ref_changed[in_r].mean() < p.min_changed_fraction:
            continue
        in_e = groups_e.get((kx, ky), empty)
        if len(in_e) < p.min_points:
            continue
        cand = np.sort(np.concatenate([groups_r.get((kx + i, ky + j), empty) for i in (-1, 0, 1)
                                       for j in (-1, 0, 1)])) if near_ok else None
        try:
            fit = _voxel_fit(epoch_points[in_e], ref_points, ref_normals,
                             IcpParams(max_distance_m=p.max_distance_m, estimate_rotation=False,
                                       min_pairs=p.min_points // 2), cand)
        except IcpError:
            continue
        centre = ref_points[in_r].mean(axis=0)
        starts.append(centre)
        ends.append(centre - np.asarray(fit.translation_m))
        rms.append(fit.rms_after_m)
    return (np.asarray(starts, dtype=np.float64).reshape(-1, 3), np.asarray(ends, dtype=np.float64).reshape(-1, 3),
            np.asarray(rms, dtype=np.float64))


def voxel_vectors_consistent(start_m: FloatArray, end_m: FloatArray, params: VoxelIcpParams) -> NDArray[np.bool_]:
    """True for the voxel vectors that pass the normalised median test against the adjacent voxels."""
    if params.median_test is None:
        return np.ones(len(start_m), dtype=bool)
    return median_test(start_m, end_m - start_m, eps_m=params.median_test_eps_m, radius_m=1.5 * params.voxel_m,
                       threshold=params.median_test)

