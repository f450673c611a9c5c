"""Point-to-plane ICP: known 3D shifts and small rotations recovered; rotation dropped when unsupported."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.pipeline.grid import GridGeometry
from server.pipeline.icp import IcpError, IcpParams, _skew_rotation, grid_to_points, icp_point_to_plane


def hill_grid(n: int = 120, cell: float = 0.5) -> tuple[np.ndarray, GridGeometry]:
    rows, cols = np.mgrid[0:n, 0:n].astype(float)
    e, nn = cols * cell, -rows * cell
    h = 4 * np.sin(e / 6.0) + 3 * np.cos(nn / 5.0) + 2 * np.sin((e - nn) / 4.0)
    return h, GridGeometry(transform=(cell, 0.0, 0.0, 0.0, -cell, 0.0), shape=(n, n))


def test_grid_normals_point_up_and_along_gradient() -> None:
    _rows, cols = np.mgrid[0:20, 0:20].astype(float)
    plane = 0.5 * cols * 2.0  # h = 0.5 x (x = 2 * col)
    pts, nrm = grid_to_points(plane, GridGeometry(transform=(2.0, 0, 0, 0, -2.0, 0), shape=(20, 20)))
    np.testing.assert_allclose(nrm[0], np.array([-0.5, 0.0, 1.0]) / math.sqrt(1.25), atol=1e-9)
    assert pts.shape == (400, 3)


@pytest.mark.parametrize("rot_deg", [(0.0, 0.0, 0.0), (0.2, -0.15, 0.3)])
def test_recovers_known_shift_and_rotation(rot_deg: tuple[float, float, float]) -> None:
    h, geo = hill_grid()
    target, normals = grid_to_points(h, geo)
    rng = np.random.default_rng(5)
    r = _skew_rotation(np.radians(np.array(rot_deg)))
    t = np.array([0.12, -0.08, 0.05])
    centre = target.mean(axis=0)
    # source = inverse transform of a subsample of the target, with 5 mm noise
    pick = rng.choice(len(target), 4000, replace=False)
    src = (target[pick] - centre - t) @ r + centre + rng.normal(0, 0.005, (4000, 3))
    fit = icp_point_to_plane(src, target, normals)
    assert fit.converged
    moved = fit.apply(src)
    assert float(np.sqrt(np.mean(np.sum((moved - target[pick]) ** 2, axis=1)))) < 0.03
    assert fit.rms_after_m < 0.01 < fit.rms_before_m
    if rot_deg == (0.0, 0.0, 0.0):
        np.testing.assert_allclose(fit.translation_m, t, atol=0.01)
    else:
        np.testing.assert_allclose(fit.rotation_deg(), rot_deg, atol=0.05)


def test_flat_ground_gives_translation_only() -> None:
    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 50, (3000, 2))
    target = np.column_stack([xy, np.zeros(3000)])
    normals = np.tile([0.0, 0.0, 1.0], (3000, 1))
    src = target[:1500] + np.array([0.0, 0.0, -0.04])
    fit = icp_point_to_plane(src, target, normals, IcpParams(max_distance_m=0.5))
    assert not fit.rotation_estimated
    assert fit.translation_m[2] == pytest.approx(0.04, abs=1e-6)


def test_no_overlap_refused() -> None:
    h, geo = hill_grid(40)
    target, normals = grid_to_points(h, geo)
    with pytest.raises(IcpError, match="pairs"):
        icp_point_to_plane(target + 100.0, target, normals)


def test_voxel_icp_vectors_recover_a_moved_block() -> None:
    from server.pipeline.icp import VoxelIcpParams, grid_points_indexed, voxel_icp_vectors

    n, cell = 160, 0.25
    rows, cols = np.mgrid[0:n, 0:n].astype(float)

    def rough(e: np.ndarray, nn: np.ndarray) -> np.ndarray:
        return np.asarray(0.4 * np.sin(e / 1.3) * np.cos(nn / 1.7) + 0.3 * np.sin((e + nn) / 0.9))

    e, nn = cols * cell, -rows * cell
    ref = rough(e, nn)
    move = np.array([0.2, -0.1, 0.05])
    later = rough(e - move[0], nn - move[1]) + move[2]  # the whole 40 x 40 m surface moved
    geo = GridGeometry(transform=(cell, 0.0, 0.0, 0.0, -cell, 0.0), shape=(n, n))
    pts, nrm, r_idx, _ = grid_points_indexed(ref, geo)
    assert len(r_idx) == len(pts)
    ep, _ = grid_points_indexed(later, geo)[:2]
    start, end, rms = voxel_icp_vectors(pts, nrm, np.ones(len(pts), dtype=bool), ep, VoxelIcpParams())
    assert len(start) >= 9
    inner = (start[:, 0] > 5) & (start[:, 0] < 35) & (start[:, 1] < -5) & (start[:, 1] > -35)
    np.testing.assert_allclose(np.median(end[inner] - start[inner], axis=0), move, atol=0.01)
    assert np.all(rms[inner] < 0.01)
