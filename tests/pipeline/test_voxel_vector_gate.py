"""Voxel ICP vectors that disagree with all their adjacent voxels (a fit locked on the wrong ground) are dropped."""

from __future__ import annotations

import numpy as np

from server.pipeline.icp import VoxelIcpParams, voxel_vectors_consistent


def voxel_field(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Vectors at the centres of 10 m voxels over a 60 x 60 m lobe moving ~1.4 m downslope, 2 cm noise."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.arange(5.0, 60.0, 10.0), np.arange(5.0, 60.0, 10.0))
    start = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    move = np.column_stack([0.2 + 0.002 * start[:, 0], 1.4 + 0.003 * start[:, 1], np.full(x.size, -0.15)])
    return start, start + move + rng.normal(0.0, 0.02, size=move.shape)


def test_a_voxel_locked_on_the_wrong_ground_is_dropped_and_its_neighbours_kept() -> None:
    start, end = voxel_field(1)
    wrong = 14
    end[wrong] = start[wrong] + np.array([-0.8, -0.55, -0.43])  # the full-res twin's case: 2.3 m off
    keep = voxel_vectors_consistent(start, end, VoxelIcpParams())
    assert not keep[wrong]
    assert keep.sum() == len(keep) - 1


def test_a_smooth_field_keeps_every_voxel_and_the_test_can_be_switched_off() -> None:
    start, end = voxel_field(2)
    assert voxel_vectors_consistent(start, end, VoxelIcpParams()).all()
    end[3] += 5.0
    assert voxel_vectors_consistent(start, end, VoxelIcpParams(median_test=None)).all()


def test_an_isolated_voxel_is_not_judged() -> None:
    start = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0, 100.0, 0.0]])
    end = start + np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 3.0]])
    assert voxel_vectors_consistent(start, end, VoxelIcpParams()).all()
