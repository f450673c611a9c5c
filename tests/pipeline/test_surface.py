"""Slope-frame gridding: known planes, medians robust to blunders, spread, precision, ortho, mesh."""

from __future__ import annotations

import numpy as np
import pytest

from server.pipeline import surface
from server.pipeline.slope_frame import fit_slope_frame
from server.pipeline.surface import grid_points, grid_spec_for, map_view_surface, mesh_from_grid, slope_surface
from shared.geometry.slope_frame import SlopeFrame


def _slope_points(rng: np.random.Generator, n: int = 20000, noise: float = 0.02):
    frame = SlopeFrame.from_dip(55.0, 180.0, np.array([1000.0, 2000.0, 1500.0]))
    uvw = np.column_stack([rng.uniform(-50, 50, n), rng.uniform(-40, 40, n), rng.normal(0, noise, n)])
    return frame, frame.to_world(uvw), uvw


def test_fit_recovers_a_steep_plane_despite_outliers():
    rng = np.random.default_rng(0)
    truth, xyz, _ = _slope_points(rng)
    xyz[:500] += rng.normal(0, 5.0, (500, 3))  # vegetation / blunders
    frame = fit_slope_frame(xyz, rng=1)
    assert float(frame.normal @ truth.normal) > 0.99999
    assert abs(frame.inclination_deg - 55.0) < 0.05
    assert frame.normal[2] > 0  # outward = upward component
    np.testing.assert_allclose(np.cross(frame.axes[0], frame.axes[1]), frame.axes[2], atol=1e-12)


def test_grid_median_count_spread_and_precision():
    rng = np.random.default_rng(2)
    frame, xyz, _uvw = _slope_points(rng, n=40000, noise=0.02)
    xyz[:100] += frame.normal * 3.0  # gross errors along the normal
    sigma = np.full(len(xyz), 0.05, np.float32)
    rgb = np.tile(np.array([[10, 200, 30]], np.uint8), (len(xyz), 1))
    grid = slope_surface(xyz, sigma, rgb, frame, cell_m=2.0, height_method="median")
    filled = grid.count > 0
    assert grid.coverage > 0.95
    assert grid.count.sum() == len(xyz)
    assert np.nanmax(np.abs(grid.height_m)) < 0.1  # medians ignore the 3 m blunders
    assert abs(float(np.nanmedian(grid.spread_m)) - 0.02) < 0.005  # NMAD of N(0, 2 cm)
    expected = 1.2533 * 0.05 / np.sqrt(grid.count[filled])
    np.testing.assert_allclose(grid.precision_m[filled], expected, rtol=1e-5)
    assert (grid.ortho_rgb[filled] == [10, 200, 30]).all()


def test_plane_cells_give_the_centre_height_wherever_the_points_fall(monkeypatch):
    rng = np.random.default_rng(4)
    n = 60000
    u, v = rng.uniform(0, 20, n), rng.uniform(0, 20, n)
    keep = (u % 1.0 < 0.1) | (u % 1.0 > 0.45)  # a hole across each 1 m cell: its points sit off centre
    u, v = u[keep], v[keep]
    h = 0.3 * u - 0.2 * v + 5.0  # sloping micro-relief inside every cell
    blunder = rng.random(len(h)) < 0.05
    h_obs = np.where(blunder, h + 2.0, h)
    uvh = np.column_stack([u, v, h_obs])
    spec = grid_spec_for(u, v, 1.0)
    sigma = np.full(len(h), 0.04, np.float32)
    rgb = np.zeros((len(h), 3), np.uint8)
    plane = grid_points(uvh, sigma, rgb, spec, None)
    median = grid_points(uvh, sigma, rgb, spec, None, height_method="median")
    uu, vv = spec.centres()
    truth = 0.3 * uu - 0.2 * vv + 5.0
    np.testing.assert_allclose(plane.height_m, truth, atol=2e-5)  # float32 heights; blunders rejected
    assert float(np.nanmedian(np.abs(median.height_m - truth))) > 0.02  # the median follows where points fall
    # least-squares precision of the centre value: about sigma / sqrt(count) for points spread over the cell
    ratio = plane.precision_m * np.sqrt(plane.count) / 0.04
    assert 1.0 < float(np.median(ratio)) < 1.3
    monkeypatch.setattr(surface, "PLANE_CHUNK_POINTS", 7001)  # the moment sums accumulate over chunks
    chunked = grid_points(uvh, sigma, rgb, spec, None)
    np.testing.assert_allclose(chunked.height_m, plane.height_m, atol=1e-6)
    np.testing.assert_allclose(chunked.precision_m, plane.precision_m, rtol=1e-6)
    with pytest.raises(ValueError, match="cell height method"):
        grid_points(uvh, sigma, rgb, spec, None, height_method="mean")


def test_neighbour_points_halve_the_noise_of_a_cell_and_stop_at_a_scarp(monkeypatch):
    rng = np.random.default_rng(7)
    n = 400_000
    u, v = rng.uniform(0, 40, n), rng.uniform(0, 40, n)
    h_true = 0.4 * u + 0.1 * v + np.where(u >= 20.0, 1.0, 0.0)  # a 1 m scarp on a cell edge
    uvh = np.column_stack([u, v, h_true + rng.normal(0.0, 0.05, n)])
    spec = grid_spec_for(u, v, 1.0)
    sigma = np.full(n, 0.05, np.float32)
    uu, vv = spec.centres()
    truth = 0.4 * uu + 0.1 * vv + np.where(uu >= 20.0, 1.0, 0.0)
    own = grid_points(uvh, sigma, None, spec, None, neighbour_weight=0.0)
    wide = grid_points(uvh, sigma, None, spec, None, neighbour_weight=0.25)
    err_own, err_wide = own.height_m - truth, wide.height_m - truth
    away = np.abs(uu - 20.0) > 1.5
    # i.i.d. noise: the centre value of the weighted plane keeps (1 + 2 w^2)^2 / (1 + 2 w)^4 = 1/4 of the variance
    assert 0.4 < float(np.std(err_wide[away]) / np.std(err_own[away])) < 0.6
    assert abs(float(np.mean(err_wide[away]))) < 1e-3  # a plane's neighbours lie on it: no bias
    edge = (np.abs(uu - 20.0) < 1.0) & (uu > 1) & (uu < 39)
    assert float(np.max(np.abs(err_wide[edge]))) < 0.04  # the other side of the scarp is left out
    monkeypatch.setattr(surface, "GATE_K", 1e9)  # without the gate the edge cells lean 17 cm across
    ungated = grid_points(uvh, sigma, None, spec, None, neighbour_weight=0.25)
    assert float(np.median(np.abs(ungated.height_m - truth)[edge])) > 0.1
    # the precision layer keeps the cell's own points (in a stereo cloud neighbours share its matching windows)
    np.testing.assert_allclose(wide.precision_m, own.precision_m)
    assert (wide.count == own.count).all()
    with pytest.raises(ValueError, match="neighbour weight"):
        grid_points(uvh, sigma, None, spec, None, neighbour_weight=1.5)


def test_empty_cells_take_no_part_in_the_neighbour_gate(monkeypatch):
    rng = np.random.default_rng(8)
    n = 400_000
    u, v = rng.uniform(0, 40, n), rng.uniform(0, 40, n)
    h_true = 1000.0 + 0.4 * u + 0.1 * v + np.where(u >= 20.0, 1.0, 0.0)  # far from 0: garbage 0 is far off
    kept_cells = rng.random((40, 40)) < 0.45  # most neighbour pairs of a filled cell have an empty side
    inside = kept_cells[v.astype(int), u.astype(int)]
    uvh = np.column_stack([u, v, h_true + rng.normal(0.0, 0.05, n)])[inside]
    sigma = np.full(len(uvh), 0.05, np.float32)
    spec = surface.GridSpec(0.0, 0.0, 1.0, 40, 40)
    uu, vv = spec.centres()
    truth = 1000.0 + 0.4 * uu + 0.1 * vv + np.where(uu >= 20.0, 1.0, 0.0)
    clean = grid_points(uvh, sigma, None, spec, None, neighbour_weight=0.25)
    edge = (np.abs(uu - 20.0) < 1.0) & np.isfinite(clean.height_m)
    assert edge.sum() >= 20
    assert float(np.max(np.abs((clean.height_m - truth)[edge]))) < 0.04  # the scarp's other side stays out
    # whatever an empty cell's slot held before (here zeros), it is not ground the gate may measure against
    monkeypatch.setattr(np, "empty", lambda shape, dtype=float, *a, **k: np.zeros(shape, dtype))
    poisoned = grid_points(uvh, sigma, None, spec, None, neighbour_weight=0.25)
    np.testing.assert_array_equal(poisoned.height_m, clean.height_m)


def test_a_cell_without_a_plane_of_its_own_takes_only_its_own_side_of_a_scarp():
    rng = np.random.default_rng(3)
    n = 40 * 12 * 250
    u, v = rng.uniform(0, 12, n), rng.uniform(0, 40, n)
    col, row = u.astype(int), v.astype(int)
    thin = np.isin(col, (5, 6)) & (row % 4 == 1)  # thin cells on both edges of the scarp: 3 points each
    block = (np.abs(col - 2) <= 1) & (np.abs(row - 22) <= 1)  # 3 x 3 cells of 5 points: no plane among them
    rank = np.zeros(n, int)
    order = np.argsort(row * 12 + col, kind="stable")
    key = (row * 12 + col)[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    rank[order] = np.arange(n) - np.repeat(starts, np.diff(np.r_[starts, n]))
    keep = ~(thin | block) | (thin & (rank < 3)) | (block & (rank < 5))
    u, v = u[keep], v[keep]
    h = 0.4 * u + 0.1 * v + np.where(u >= 6.0, 1.0, 0.0) + rng.normal(0.0, 0.02, len(u))
    spec = surface.GridSpec(0.0, 0.0, 1.0, 40, 12)
    uu, vv = spec.centres()
    truth = 0.4 * uu + 0.1 * vv + np.where(uu >= 6.0, 1.0, 0.0)
    sigma = np.full(len(u), 0.02, np.float32)
    own = grid_points(np.column_stack([u, v, h]), sigma, None, spec, None, neighbour_weight=0.0)
    wide = grid_points(np.column_stack([u, v, h]), sigma, None, spec, None, neighbour_weight=0.15)
    thin_cells = np.isin(np.arange(12), (5, 6))[None, :] & (np.arange(40) % 4 == 1)[:, None]
    assert (own.count[thin_cells] == 3).all()
    # alone, three points give their median, off the centre on a 0.4 slope; with the same side's
    # neighbours the plane's centre value, and nothing from across the 1 m scarp
    assert float(np.median(np.abs(own.height_m - truth)[thin_cells])) > 0.03
    assert float(np.max(np.abs(wide.height_m - truth)[thin_cells])) < 0.02
    # cells without planes judge each other against the grid's median slope: the block's centre takes them
    assert own.count[22, 2] == 5 and abs(float(own.height_m[22, 2] - truth[22, 2])) > 0.03
    assert abs(float(wide.height_m[22, 2] - truth[22, 2])) < 0.015


def test_a_cell_keeps_its_own_plane_when_the_pooled_points_are_unsound():
    du = np.array([-0.4, 0.4, -0.4, 0.4, 0.3, 0.35])
    dv = np.array([-0.4, -0.4, 0.4, 0.4, 0.3, 0.35])
    line_u = np.linspace(2.05, 2.95, 4000)  # the right neighbour's points all on one row: no plane of its own
    u = np.r_[1.5 + du, line_u]
    v = np.r_[1.5 + dv, np.full(line_u.size, 1.5)]
    h = 5.0 + 0.02 * u
    spec = surface.GridSpec(0.0, 0.0, 1.0, 3, 3)
    grid = grid_points(np.column_stack([u, v, h]), np.full(len(u), 0.01, np.float32), None, spec, None)
    # the median of the centre cell's points lies 6.5 mm off its centre value; its own plane does not
    assert abs(float(grid.height_m[1, 1]) - 5.03) < 1e-4


def test_grid_cells_hold_exactly_their_points():
    uvh = np.array([[0.5, 0.5, 1.0], [0.7, 0.2, 3.0], [1.5, 0.5, 5.0], [0.5, 1.5, 7.0], [1.2, 1.9, 9.0]])
    spec = grid_spec_for(uvh[:, 0], uvh[:, 1], 1.0)
    g = grid_points(uvh, np.ones(5, np.float32), np.zeros((5, 3), np.uint8), spec, None)
    assert (spec.rows, spec.cols) == (2, 2)
    np.testing.assert_array_equal(g.count, [[2, 1], [1, 1]])
    np.testing.assert_array_equal(g.height_m, [[2.0, 5.0], [7.0, 9.0]])


def test_map_view_grid_is_north_up():
    xyz = np.array([[10.2, 20.9, 1.0], [10.2, 20.1, 2.0], [11.9, 20.1, 3.0]])
    g = map_view_surface(xyz, np.ones(3, np.float32), np.zeros((3, 3), np.uint8), 1.0)
    a, _b, c, _d, e, f = g.spec.transform()
    assert (a, e, c, f) == (1.0, -1.0, 10.0, 21.0)
    np.testing.assert_array_equal(g.height_m, [[1.5, 3.0]])


def test_mesh_connects_neighbours_and_skips_cliffs():
    rng = np.random.default_rng(3)
    frame, xyz, _ = _slope_points(rng, n=20000, noise=0.0)
    g = slope_surface(xyz, np.ones(len(xyz), np.float32), np.zeros((len(xyz), 3), np.uint8), frame, 4.0)
    verts, _, faces = mesh_from_grid(g)
    full = int(((g.count[:-1, :-1] > 0) & (g.count[1:, 1:] > 0) & (g.count[:-1, 1:] > 0)
                & (g.count[1:, :-1] > 0)).sum())
    assert len(faces) == 2 * full
    assert len(verts) == int((g.count > 0).sum())
    # vertices are world points on the plane
    assert np.abs(frame.to_slope(verts)[:, 2]).max() < 1e-6
    cliff = g.height_m.copy()
    cliff[:, g.spec.cols // 2:] += 50.0
    g2 = type(g)(g.spec, g.frame, cliff, g.count, g.spread_m, g.precision_m, g.ortho_rgb)
    assert len(mesh_from_grid(g2)[2]) < len(faces)


def test_too_large_grid_is_refused():
    with pytest.raises(ValueError, match="too large"):
        grid_spec_for(np.array([0.0, 1e6]), np.array([0.0, 1e6]), 0.01)
