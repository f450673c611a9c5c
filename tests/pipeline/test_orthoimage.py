"""The orthoimage sampled in the picture: a faithful image of the ground that repeats between epochs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from server.pipeline.orthoimage import footprint_blur, projected_ortho
from server.pipeline.rectify import remap_image
from server.pipeline.stereo_surface import ReferenceSurface, SurfaceParams, surface_from_pair
from server.pipeline.surface import slope_surface
from tests.pipeline.rendered_slope import cameras, render, scene


def _corr(a: np.ndarray, b: np.ndarray, where: np.ndarray) -> float:
    return float(np.corrcoef(a[where].astype(float), b[where].astype(float))[0, 1])


@pytest.fixture(scope="module")
def epochs():
    """The rendered slope, then the same slope moved 1 m along its normal (its texture stays at the same u, v)."""
    frame, tex, cell = scene()
    left, right = cameras()
    il = render(left, frame, tex, cell)
    first = surface_from_pair(il, render(right, frame, tex, cell), left, right, (450.0, 700.0), SurfaceParams())
    ref = ReferenceSurface(first.frame, first.slope_grid)
    second = surface_from_pair(render(left, frame, tex, cell, bump_m=1.0), render(right, frame, tex, cell, bump_m=1.0),
                               left, right, (450.0, 700.0), reference=ref)
    return frame, tex, cell, first, second, il


def test_orthoimage_shows_the_texture_at_the_cell_centres(epochs):
    frame, tex, tex_cell, first, _, _ = epochs
    grid = first.slope_grid
    measured = grid.count > 0
    assert (grid.ortho_rgb[~measured] == 0).all()  # cells without points may be hidden: left black
    # the truth: the texture averaged over a cell, at each cell centre's true (u, v)
    k = round(grid.spec.cell_m / tex_cell)
    centres = frame.to_slope(grid.cell_centres_world()[0].reshape(-1, 3)).reshape(*grid.height_m.shape, 3)
    half = tex.shape[0] * tex_cell / 2
    truth = cv2.remap(cv2.blur(tex, (k, k)), ((centres[..., 0] + half) / tex_cell).astype(np.float32),
                      ((centres[..., 1] + half) / tex_cell).astype(np.float32), cv2.INTER_LINEAR)
    grey = grid.ortho_rgb[..., 1]
    assert _corr(grey, truth, measured) > 0.85
    # a sample one cell off is a different image: the projection hits the cell, not a neighbour
    pairs = measured[:, 1:] & measured[:, :-1]
    assert _corr(grey[:, 1:], truth[:, :-1], pairs) < _corr(grey, truth, measured) - 0.1


def test_orthoimage_repeats_between_epochs_better_than_point_colours(epochs):
    _, _, _, first, second, _ = epochs
    both = (first.slope_grid.count > 0) & (second.slope_grid.count > 0)
    o1, o2 = (e.slope_grid.ortho_rgb[..., 1].astype(float) for e in (first, second))
    # the grid stage's own orthoimage: the mean colour of whichever points fell into each cell
    m1, m2 = (slope_surface(e.cloud.xyz_m, e.cloud.sigma_m, e.cloud.rgb, first.frame, first.slope_grid.spec.cell_m,
                            first.slope_grid.spec).ortho_rgb[..., 1].astype(float) for e in (first, second))
    projected, point_mean = np.mean(np.abs(o1 - o2)[both]), np.mean(np.abs(m1 - m2)[both])
    assert projected < 1.5 and projected < 0.5 * point_mean  # grey levels (0-255)
    assert _corr(o1, o2, both) > 0.98


def test_colour_pictures_give_rgb_orthoimages(epochs):
    *_, first, _, il = epochs
    grid = first.slope_grid
    measured = grid.count > 0
    bgr = np.dstack([il, np.zeros_like(il), np.full_like(il, 255)])  # blue carries the texture, red is full
    footprint = grid.spec.cell_m / first.qc["ground_pixel_m"]
    rgb = projected_ortho(grid, first.rect, footprint_blur(remap_image(bgr, first.rect.map_left), footprint))
    assert np.median(rgb[measured][:, 0]) == 255 and rgb[measured][:, 1].max() == 0
    assert _corr(rgb[..., 2], grid.ortho_rgb[..., 1], measured) > 0.99  # the grey run's orthoimage


def test_footprint_blur_is_a_box_wide_gaussian():
    img = np.zeros((41, 61), np.uint8)
    img[:, 30:] = 250  # a step edge
    row = footprint_blur(img, 12.0)[20].astype(float) / 250.0  # sigma = 12 / sqrt(12) = 3.46 px
    x = np.arange(61, dtype=float)
    lo, hi = np.interp(0.1587, row, x), np.interp(0.8413, row, x)  # one sigma either side of the edge
    assert (hi - lo) / 2 == pytest.approx(np.sqrt(12.0), rel=0.05)
    assert footprint_blur(img, 0.5) is img  # under a pixel: unchanged
