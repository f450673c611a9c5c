"""The batched fast paths of the change matchers against their plain one-at-a-time versions (issue #25)."""

from __future__ import annotations

import cv2
import numpy as np

from server.pipeline.correspond import patch_height_change, patch_height_changes
from server.pipeline.icp import IcpParams, VoxelIcpParams, _voxel_fit, icp_point_to_plane
from server.pipeline.similarity import refine_translation, refine_translations, sample_patches


def texture(seed: int, shape: tuple[int, int] = (120, 140)) -> np.ndarray:
    """Smooth random texture, float32."""
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(shape[0] // 4, shape[1] // 4)).astype(np.float32)
    return np.asarray(cv2.resize(base, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC), dtype=np.float32)


def test_sample_patches_equals_getrectsubpix_with_replicated_borders() -> None:
    img = texture(1)
    cols = np.array([30.25, 5.5, 138.9, 70.0])
    rows = np.array([40.75, 2.125, 118.6, 60.0])
    got = sample_patches(img, cols, rows, (21, 15))
    for k in range(len(cols)):
        want = cv2.getRectSubPix(img, (15, 21), (float(cols[k]), float(rows[k])))
        assert np.allclose(got[k], want, atol=2e-3 * float(np.abs(img).max()))


def test_refine_translations_matches_refine_translation_one_by_one() -> None:
    img = texture(2)
    shifted = np.asarray(cv2.warpAffine(img, np.float32([[1, 0, 0.37], [0, 1, -0.21]]), (140, 120),
                                        flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT), dtype=np.float32)
    rng = np.random.default_rng(3)
    centres = rng.integers(20, 100, size=(40, 2))
    hw = 10
    templates = np.stack([img[r - hw:r + hw + 1, c - hw:c + hw + 1] for r, c in centres])
    templates[0] = 1.0  # flat: no gradient, refused (start returned)
    starts_c = centres[:, 1] + rng.uniform(-0.5, 0.5, 40)
    starts_r = centres[:, 0] + rng.uniform(-0.5, 0.5, 40)
    bc, br, bok = refine_translations(templates, shifted, starts_c, starts_r)
    for k in range(40):
        c, r, ok = refine_translation(templates[k], shifted, float(starts_c[k]), float(starts_r[k]))
        assert bool(bok[k]) == ok
        assert abs(bc[k] - c) < 1e-3 and abs(br[k] - r) < 1e-3
    moved = bok & (np.arange(40) > 0)
    assert moved.sum() > 30
    assert abs(np.median(bc[moved] - centres[moved, 1]) - 0.37) < 0.05
    assert abs(np.median(br[moved] - centres[moved, 0]) + 0.21) < 0.05


def test_patch_height_changes_matches_patch_height_change() -> None:
    rng = np.random.default_rng(4)
    h1 = rng.normal(size=(60, 70))
    h2 = h1 + 0.3 + rng.normal(scale=0.01, size=h1.shape)
    h1[10:30, 10:20] = np.nan  # holes: some patches lose more than half their cells
    cols = rng.integers(8, 62, 50)
    rows = rng.integers(8, 52, 50)
    dc, dr = rng.uniform(-1.5, 1.5, 50), rng.uniform(-1.5, 1.5, 50)
    got = patch_height_changes(h1, h2, cols, rows, dc, dr, 5)
    want = np.array([patch_height_change(h1, h2, int(c), int(r), float(a), float(b), 5)
                     for c, r, a, b in zip(cols, rows, dc, dr, strict=True)])
    assert np.isnan(want).any() and np.isfinite(want).any()
    assert np.array_equal(np.isnan(got), np.isnan(want))
    assert np.allclose(got[np.isfinite(got)], want[np.isfinite(want)], atol=1e-12)


def test_voxel_fit_against_nearby_points_equals_the_fit_against_all() -> None:
    rng = np.random.default_rng(5)
    xy = rng.uniform(0, 100, size=(20000, 2))
    z = 0.3 * np.sin(xy[:, 0] / 3) + 0.2 * np.cos(xy[:, 1] / 2)
    target = np.column_stack([xy, z])
    gx, gy = 0.1 * np.cos(xy[:, 0] / 3), -0.1 * np.sin(xy[:, 1] / 2)
    normals = np.column_stack([-gx, -gy, np.ones(len(xy))])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    inside = (xy[:, 0] > 40) & (xy[:, 0] < 50) & (xy[:, 1] > 40) & (xy[:, 1] < 50)
    source = target[inside] + np.array([0.05, -0.04, 0.03])
    params = IcpParams(max_distance_m=VoxelIcpParams().max_distance_m, estimate_rotation=False, min_pairs=100)
    near = _voxel_fit(source, target, normals, params)
    full = icp_point_to_plane(source, target, normals, params)
    assert np.allclose(near.translation_m, full.translation_m, atol=1e-12)
    assert near.pairs == full.pairs and near.iterations == full.iterations


def test_batched_paths_take_no_patches() -> None:
    img = texture(6)
    c, r, ok = refine_translations(np.zeros((0, 21, 21), np.float32), img, np.zeros(0), np.zeros(0))
    assert c.shape == r.shape == ok.shape == (0,)
    none = np.zeros(0, dtype=np.int64)
    assert patch_height_changes(img.astype(float), img.astype(float), none, none, np.zeros(0), np.zeros(0), 3
                                ).shape == (0,)


def test_sample_patches_windows_equal_the_gathers_to_the_bit() -> None:
    from server.pipeline.similarity import _patch_grid, _sample_gathered

    rng = np.random.default_rng(11)
    img = rng.uniform(0, 255, size=(90, 120)).astype(np.float32)
    # inside, at the borders (clamped: the gathers) and beyond them; integer centres too (zero fractions)
    cols = np.concatenate([rng.uniform(12, 108, 300), rng.uniform(-3, 6, 20), [50.0, 60.5, 119.2]])
    rows = np.concatenate([rng.uniform(12, 78, 300), rng.uniform(84, 93, 20), [40.0, 30.0, 2.0]])
    for shape in ((21, 21), (7, 9)):
        got = sample_patches(img, cols, rows, shape)
        fx, fy, xa, xb, ya, yb = _patch_grid(cols, rows, shape, img.shape)
        want = _sample_gathered(img.astype(np.float64).ravel(), img.shape[1], fx, fy, xa, xb, ya, yb)
        assert got.shape == want.shape and np.array_equal(got, want)
