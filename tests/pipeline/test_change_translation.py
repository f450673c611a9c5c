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
from server.pipeline.change import ChangeParams, TrackParams, measure_change, track_points
from server.pipeline.correspond import EpochGrid
from server.pipeline.grid import GridGeometry
from shared.geometry.camera import Camera, CameraModel, Pose
from shared.geometry.rotation import look_at_r_cw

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


def _render(cam: Camera, texture: np.ndarray, texel_m: float, move: np.ndarray | None) -> np.ndarray:
    """Picture of the plane z = -0.5 y with texture(x, y); inside |x|, |y| < 15 m it is moved by move."""
    h, w = cam.model.height_px, cam.model.width_px
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    d = cam.rays(np.stack([uu.ravel(), vv.ravel()], axis=1))
    c = cam.pose.centre_m
    n = np.array([0.0, 0.5, 1.0])  # plane n . X = 0
    t = -(c @ n) / (d @ n)
    x = c + t[:, None] * d
    if move is not None:
        block = (np.abs(x[:, 0]) < 15) & (np.abs(x[:, 1]) < 15)
        x[block] -= move
    half = texture.shape[0] / 2
    img = ndimage.map_coordinates(texture, [x[:, 1] / texel_m + half, x[:, 0] / texel_m + half], order=3)
    return img.reshape(h, w).astype(np.float32)


def test_picture_tracking_measures_a_slide_along_the_surface() -> None:
    rng = np.random.default_rng(5)
    texel = 0.1
    texture = ndimage.gaussian_filter(rng.normal(size=(1000, 1000)), 6.0)  # ~2 px: no aliasing
    texture = 120 + 40 * texture / texture.std()
    model = CameraModel(360, 260, 700.0, 700.0, 179.5, 129.5)
    cams = {k: Camera(model, Pose(np.array(c), look_at_r_cw(np.array(c), np.zeros(3))))
            for k, c in (("left", (-30.0, -140.0, 130.0)), ("right", (30.0, -140.0, 130.0)))}
    move = np.array([0.05, 0.36, -0.18])  # in the plane z = -0.5 y: no change along its normal
    before = {k: _render(c, texture, texel, None) for k, c in cams.items()}
    after = {k: _render(c, texture, texel, move) for k, c in cams.items()}
    rng_noise = np.random.default_rng(6)
    after = {k: a + rng_noise.normal(0, 1.0, a.shape).astype(np.float32) for k, a in after.items()}
    points = np.array([[0.0, 0.0, 0.0], [6.0, -6.0, 3.0], [32.0, 20.0, -10.0]])
    tracks = track_points(before, after, cams, cams, points, TrackParams(search_px=6), normal=np.array([0.0, 0.5, 1.0]))
    for tr in tracks[:2]:
        assert tr.count >= 7
        assert np.linalg.norm(np.array(tr.delta_m) - move) < 0.02, tr
    assert tracks[2].count >= 7 and tracks[2].magnitude_m < 0.015
    with pytest.raises(ValueError, match="two cameras"):
        track_points({"left": before["left"]}, after, cams, cams, points)


def test_area_matcher_in_parts_equals_it_in_one_to_the_bit() -> None:
    from server.pipeline.area_correlation import area_chips, area_correlation, area_match, area_vectors

    ref, ep, _, _ = sliding_block(seed=5)
    ref_f = EpochGrid(height=fill_gaps(ref.height), ortho=fill_gaps(ref.ortho), geometry=ref.geometry)
    ep_f = EpochGrid(height=fill_gaps(ep.height), ortho=fill_gaps(ep.ortho), geometry=ep.geometry)
    whole = area_correlation(ref_f, ep_f, None)
    assert len(whole) > 50
    chips = area_chips(ref_f, ep_f, None)
    for n in (2, 3, 7):
        split = area_vectors(chips, [area_match(chips, part) for part in chips.parts(n)])
        assert split.stats == whole.stats
        for name in ("start_m", "end_m", "quality"):
            assert np.array_equal(getattr(split, name), getattr(whole, name)), (n, name)
