"""A block sliding along its own surface: almost no change along the normal, yet its virtual points move.

The change mask (DEM difference) cannot see such a slide; the virtual points and the area matcher must
measure it anyway. The grids carry the stereo gridding's camera-fixed hole pattern (the same cells empty in
both epochs), which locked uncorrected chips at zero motion.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from server.pipeline.area_correlation import fill_gaps
from server.pipeline.change import ChangeParams, measure_change
from server.pipeline.correspond import EpochGrid
from server.pipeline.grid import GridGeometry

CELL = 0.25
N = 160
MOVE = (0.06, 0.45, -0.01)  # along strike, down the dip, along the normal (m): a translational slide


def sliding_block(seed: int = 3) -> tuple[EpochGrid, EpochGrid, np.ndarray, np.ndarray]:
    """Reference and epoch grids (slope frame, rows down the dip), the stable mask and the block mask."""
    rng = np.random.default_rng(seed)
    big = N + 40
    tex = ndimage.gaussian_filter(rng.normal(size=(big, big)), 1.5)
    tex = 100 + 30 * tex / tex.std()
    rows, cols = np.mgrid[0:N, 0:N].astype(float)
    u, v = (cols + 0.5) * CELL, (rows + 0.5) * CELL

    def height(uu: np.ndarray, vv: np.ndarray) -> np.ndarray:  # gentle roughness on the slope plane
        return 0.05 * np.sin(uu / 3.0) + 0.04 * np.cos(vv / 2.5)

    def texture(uu: np.ndarray, vv: np.ndarray) -> np.ndarray:
        return ndimage.map_coordinates(tex, [vv / CELL - 0.5 + 20, uu / CELL - 0.5 + 20], order=3)

    block = ((u - 20) / 9) ** 2 + ((v - 20) / 11) ** 2 <= 1.0
    du, dv, dn = MOVE
    h1, o1 = height(u, v), texture(u, v)
    h2 = np.where(block, height(u - du, v - dv) + dn, h1)
    o2 = np.where(block, texture(u - du, v - dv), o1)
    holes = rng.random((N, N)) < 0.4  # the camera rays' pattern: the same cells empty in both epochs
    noise = 0.5
    geo = GridGeometry(transform=(CELL, 0.0, 0.0, 0.0, CELL, 0.0), shape=(N, N))
    ref = EpochGrid(height=np.where(holes, np.nan, h1 + rng.normal(0, 0.005, (N, N))),
                    ortho=np.where(holes, np.nan, o1 + rng.normal(0, noise, (N, N))), geometry=geo)
    ep = EpochGrid(height=np.where(holes, np.nan, h2 + rng.normal(0, 0.005, (N, N))),
                   ortho=np.where(holes, np.nan, o2 + rng.normal(0, noise, (N, N))), geometry=geo)
    stable = np.hypot(u - 20, v - 20) > 15
    return ref, ep, stable, block


@pytest.fixture(scope="module")
def slide() -> tuple[object, np.ndarray]:
    ref, ep, stable, block = sliding_block()
    points = np.array([[20.0, 20.0], [18.0, 25.0], [4.0, 4.0]])  # block centre, block lower part, stable
    params = ChangeParams(coregister=False, icp_qc=False, voxel_icp=None)
    return measure_change(ref, ep, stable, np.ones_like(stable), params, points), block


def test_change_mask_misses_the_slide_but_virtual_points_measure_it(slide: tuple[object, np.ndarray]) -> None:
    result, _ = slide
    assert result.mask.changed_area_m2 < 5.0  # |dn| and the roughness change stay below 5 cm
    assert result.points is not None
    centre, lower, still = result.points
    for pd in (centre, lower):
        assert pd.count >= 20
        err = np.linalg.norm(np.array(pd.delta_m) - np.array(MOVE))
        assert err < 0.04, (pd, err)
        assert abs(pd.delta_m[2] - MOVE[2]) < 0.02
    assert still.count >= 20
    assert still.magnitude_m < 0.02


def test_area_matcher_covers_the_block_outside_the_change_mask(slide: tuple[object, np.ndarray]) -> None:
    result, block = slide
    area = result.vectors["area"]
    cols = np.floor(area.start_m[:, 0] / CELL).astype(int)
    rows = np.floor(area.start_m[:, 1] / CELL).astype(int)
    inside = block[rows, cols]
    assert inside.sum() >= 60
    err = np.linalg.norm(area.delta_m[inside] - np.array(MOVE), axis=1)
    assert float(np.median(err)) < 0.03
    assert float(np.median(area.magnitude_m[~inside])) < 0.02
    assert result.grid_source == "area"  # no changed cells: the relaxation matcher has nothing to work on


def test_fill_gaps_interpolates_small_holes_only() -> None:
    a = np.arange(100, dtype=float).reshape(10, 10)
    holey = a.copy()
    holey[::2, ::2] = np.nan
    holey[4:10, 4:10] = np.nan  # a 6 x 6 hole: its centre is more than 2 cells from data
    out = fill_gaps(holey, max_gap_cells=2)
    assert np.isfinite(out[0, 0]) and abs(out[2, 2] - a[2, 2]) < 3.0
    assert np.isnan(out[7, 7]) and np.isfinite(out[4, 4])
    np.testing.assert_array_equal(out[np.isfinite(holey)], holey[np.isfinite(holey)])
