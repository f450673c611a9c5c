"""Correspondence matcher (seed 000) and area-correlation matcher (seed 001) on textured surfaces moved by a
known field; Harris features; the relaxation choosing terrain-consistent candidates over better-looking ones."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy import ndimage

from server.pipeline.area_correlation import AreaCorrelationParams, area_correlation
from server.pipeline.correspond import EpochGrid, MatchParams, find_candidates, match_correspondences
from server.pipeline.grid import GridGeometry, sample_bilinear
from server.pipeline.harris import HarrisParams, harris_features
from server.pipeline.relaxation import RelaxationParams, relax

CELL = 0.05
N = 240


def moved_pair(peak_move_cells: tuple[float, float], peak_dz: float, seed: int = 0,
               noise: float = 0.02) -> tuple[EpochGrid, EpochGrid, np.ndarray]:
    """Earlier/later epochs: texture and surface advected by a Gaussian landslide field (cells, metres)."""
    rng = np.random.default_rng(seed)
    tex = ndimage.gaussian_filter(rng.normal(size=(N, N)), 1.2)
    tex = (tex - tex.mean()) / tex.std()
    rows, cols = np.mgrid[0:N, 0:N].astype(float)
    h = 0.5 * np.sin(cols / 40) + 0.3 * np.cos(rows / 30)
    blob = np.exp(-(((cols - N / 2) / (N / 4)) ** 2 + ((rows - N / 2) / (N / 4)) ** 2))
    mc, mr = peak_move_cells
    c_src, r_src = cols.copy(), rows.copy()
    for _ in range(6):  # later(q) = earlier(q - d(q - d(...))): fixed point of the inverse motion
        b = sample_bilinear(blob, c_src, r_src)
        c_src, r_src = cols - mc * b, rows - mr * b
    b = sample_bilinear(blob, c_src, r_src)
    tex2 = ndimage.map_coordinates(tex, [r_src, c_src], order=3, mode="nearest")
    h2 = ndimage.map_coordinates(h, [r_src, c_src], order=1, mode="nearest") + peak_dz * b
    geo = GridGeometry(transform=(CELL, 0.0, 0.0, 0.0, -CELL, N * CELL), shape=(N, N))
    e1 = EpochGrid(height=h, ortho=tex + rng.normal(0, noise, (N, N)), geometry=geo)
    e2 = EpochGrid(height=h2, ortho=tex2 + rng.normal(0, noise, (N, N)), geometry=geo)
    return e1, e2, blob


def truth_at(blob: np.ndarray, start: np.ndarray, move: tuple[float, float], dz: float) -> np.ndarray:
    cols = start[:, 0] / CELL - 0.5
    rows = (N * CELL - start[:, 1]) / CELL - 0.5
    b = sample_bilinear(blob, cols, rows)
    # +col is east (+x); +row is south (-y)
    return np.column_stack([move[0] * b * CELL, -move[1] * b * CELL, dz * b])


@pytest.mark.parametrize(("move", "dz"), [((4.0, -2.0), -0.05), ((8.0, 3.0), 0.1)])
def test_relaxation_matcher_recovers_known_field(move: tuple[float, float], dz: float) -> None:
    e1, e2, blob = moved_pair(move, dz)
    v = match_correspondences(e1, e2, blob > 0.3)
    assert v.stats["features"] >= 40
    assert len(v) >= 0.8 * v.stats["features"]
    err = v.delta_m - truth_at(blob, v.start_m, move, dz)
    assert float(np.sqrt(np.mean(np.sum(err**2, axis=1)))) < 0.015
    assert float(np.max(np.linalg.norm(err, axis=1))) < 0.05
    np.testing.assert_allclose(v.magnitude_m, np.linalg.norm(v.delta_m, axis=1))


def test_area_correlation_recovers_known_field_ortho_and_shaded() -> None:
    e1, e2, blob = moved_pair((6.0, 2.0), 0.0)
    v = area_correlation(e1, e2, blob > 0.3)
    assert len(v) > 50
    err = v.delta_m - truth_at(blob, v.start_m, (6.0, 2.0), 0.0)
    assert float(np.median(np.linalg.norm(err, axis=1))) < 0.01
    with pytest.raises(ValueError, match="source"):
        area_correlation(e1, e2, None, AreaCorrelationParams(source="lidar"))


def test_harris_finds_square_corners_only_in_region() -> None:
    img = np.zeros((80, 80))
    img[20:40, 20:40] = 1.0
    img[50:70, 50:70] = 1.0
    region = np.zeros_like(img, dtype=bool)
    region[:45, :45] = True
    pts = harris_features(img, region, HarrisParams(nms_radius_px=3))
    assert len(pts) == 4
    corners = {(20, 20), (39, 20), (20, 39), (39, 39)}
    for c, r in pts:
        assert min(abs(c - cc) + abs(r - rr) for cc, rr in corners) <= 2
    assert len(harris_features(np.zeros((30, 30)))) == 0


def test_relaxation_prefers_terrain_consistent_candidate() -> None:
    """Wrong candidates look better (higher R) at 30 % of the features; the smooth field wins."""
    rng = np.random.default_rng(11)
    f, n = 150, 4
    xy = rng.uniform(0, 10, (f, 2))
    pos = np.column_stack([xy, np.zeros(f)])
    true = np.column_stack([0.2 + 0.01 * xy[:, 0], -0.1 + 0.005 * xy[:, 1], np.full(f, -0.03)])
    disp = true[:, None, :] + rng.uniform(-0.6, 0.6, (f, n, 3)) * np.array([1, 1, 0.2])
    correct = rng.integers(0, n, f)
    disp[np.arange(f), correct] = true + rng.normal(0, 0.003, (f, 3))
    sim = rng.uniform(0.9, 1.3, (f, n))
    sim[np.arange(f), correct] = 1.35
    fooled = rng.random(f) < 0.3
    wrong = (correct + 1) % n
    sim[fooled, wrong[fooled]] = 1.5  # a better-looking wrong match
    res = relax(pos, disp, sim, np.ones((f, n), dtype=bool))
    assert res.converged
    picked_right = res.best == correct
    assert picked_right[fooled].mean() > 0.9
    assert (picked_right & res.accepted).mean() > 0.9
    assert not (res.accepted & ~picked_right).any()
    p = res.probability
    np.testing.assert_allclose(p.sum(axis=1), 1.0)


def test_relaxation_acceptance_tightens_to_the_residuals_own_spread() -> None:
    """Matches 1 cm off the field, and 10 % of them 6 cm off (inside d = 9 cm): d tightens to 3.37 sigma."""
    rng = np.random.default_rng(5)
    f = 400
    xy = rng.uniform(0, 20, (f, 2))
    pos = np.column_stack([xy, np.zeros(f)])
    true = np.column_stack([0.3 + 0.01 * xy[:, 0], np.full(f, -0.2), np.full(f, -0.05)])
    noise = rng.normal(0, 0.006, (f, 3))  # |e| median about 1 cm
    off = rng.random(f) < 0.1
    direction = rng.normal(size=(f, 3))
    noise[off] = 0.06 * direction[off] / np.linalg.norm(direction[off], axis=1, keepdims=True)
    disp = (true + noise)[:, None, :]
    sim = np.ones((f, 1))
    valid = np.ones((f, 1), dtype=bool)
    tight = relax(pos, disp, sim, valid)
    loose = relax(pos, disp, sim, valid, RelaxationParams(accept_residual_sigmas=0.0))
    assert loose.accepted[off].mean() > 0.9  # d alone lets them through
    assert tight.accepted[off].mean() < 0.2
    assert tight.accepted[~off].mean() > 0.9
    # noise-free matches: the limit never falls below lambda, so exact fields keep every match
    exact = relax(pos, true[:, None, :], sim, valid)
    assert exact.accepted.all()


def test_relaxation_acceptance_is_the_99_percent_quantile_of_the_residuals() -> None:
    """Noise 1.2 cm per axis (limit about 4 cm, well above lambda), 10 % of the matches 6 cm off.

    3.37 sigma keeps about 98 % of the good ones and drops most of the 6 cm ones; a sigma off by the factor
    1.538 (limit 6 cm) would let them through, one 30 % too small would drop 10 % of the good ones.
    """
    rng = np.random.default_rng(6)
    f = 400
    xy = rng.uniform(0, 20, (f, 2))
    pos = np.column_stack([xy, np.zeros(f)])
    true = np.column_stack([0.3 + 0.01 * xy[:, 0], np.full(f, -0.2), np.full(f, -0.05)])
    noise = rng.normal(0, 0.012, (f, 3))
    off = rng.random(f) < 0.1
    direction = rng.normal(size=(f, 3))
    noise[off] = 0.06 * direction[off] / np.linalg.norm(direction[off], axis=1, keepdims=True)
    res = relax(pos, (true + noise)[:, None, :], np.ones((f, 1)), np.ones((f, 1), dtype=bool))
    assert res.accepted[off].mean() < 0.2
    assert res.accepted[~off].mean() > 0.95


def test_relaxation_empty_and_invalid_candidates() -> None:
    res = relax(np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3), dtype=bool))
    assert res.best.size == 0 and res.converged
    pos = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0]])
    valid = np.array([[True, False], [False, False], [True, True]])
    res = relax(pos, np.zeros((3, 2, 3)), np.ones((3, 2)), valid)
    assert res.best[1] == -1 and not res.accepted[1]
    assert res.probability[0, 1] == 0.0


@pytest.mark.parametrize(("spacing", "some_clean"), [(12, False), (20, True)])
def test_placements_touching_no_data_are_never_candidates(spacing: int, some_clean: bool) -> None:
    """No-data lines in the later epoch every `spacing` cells: with 15-cell templates, every placement touches
    one at 12; a touching placement must not come back as a candidate (with a blanked similarity) when the
    clean peaks are fewer than the candidates asked for."""
    e1, e2, blob = moved_pair((8.0, 3.0), 0.1)
    ortho, height = e2.ortho.copy(), e2.height.copy()
    ortho[:, 30:N - 30:spacing] = np.nan
    height[:, 30:N - 30:spacing] = np.nan
    later = EpochGrid(height=height, ortho=ortho, geometry=e2.geometry)
    p = MatchParams()
    border = p.template_half_px + int(np.ceil(p.max_displacement_m / CELL)) + 2
    features = harris_features(e1.ortho, blob > 0.3, HarrisParams(border_px=border))
    assert len(features) > 40
    _, _, sim, valid, rho = find_candidates(e1, later, features, p)
    assert valid.any() == some_clean
    assert (sim[valid] > 0).all() and (rho[valid] >= p.min_rho).all()


def test_weakly_correlated_matches_are_not_accepted() -> None:
    """Noise at 0.7 x the texture's contrast: the relaxation's choice is kept only above the correlation floor."""
    e1, e2, blob = moved_pair((8.0, 3.0), 0.1, noise=0.7)
    changed = blob > 0.3
    unfloored = match_correspondences(e1, e2, changed, replace(MatchParams(), accept_min_rho=0.0))
    default = match_correspondences(e1, e2, changed)
    strict = match_correspondences(e1, e2, changed, replace(MatchParams(), accept_min_rho=0.9))
    assert unfloored.stats["weak_correlation_rejected"] == 0
    assert default.stats["weak_correlation_rejected"] > 0
    assert len(default) + default.stats["weak_correlation_rejected"] == len(unfloored)
    assert len(strict) < 0.2 * len(unfloored)  # true matches under this noise correlate ~0.67
