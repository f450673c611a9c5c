"""Change mask and surface differences: thresholds, sigma sources, minimum area, slope-normal difference."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from server.pipeline.change_mask import ChangeMaskParams, change_mask
from server.pipeline.dem_difference import diff_stats, nmad, normal_difference
from server.pipeline.grid import ShiftSampler, sample_bilinear


def test_detects_blob_ignores_noise_and_small_specks() -> None:
    rng = np.random.default_rng(2)
    diff = rng.normal(0, 0.01, (100, 100))
    diff[40:60, 40:60] += 0.08  # 20 x 20 cells of 8 cm
    diff[5, 5] = 0.5  # a single gross error
    stable = np.zeros((100, 100), dtype=bool)
    stable[:, :30] = True
    cm = change_mask(diff, 0.25, stable)
    assert cm.sigma_m == pytest.approx(0.01, rel=0.15)
    assert cm.mask[40:60, 40:60].mean() > 0.95
    assert not cm.mask[5, 5]
    assert cm.mask[np.ix_(range(70, 100), range(70, 100))].sum() == 0
    assert cm.regions == 1 and cm.changed_area_m2 == pytest.approx(cm.mask.sum() * 0.25)


def test_k_sigma_raises_threshold_on_noisy_epochs() -> None:
    rng = np.random.default_rng(3)
    diff = rng.normal(0, 0.05, (80, 80))  # noisy epoch: 2 sigma = 10 cm > 5 cm
    stable = np.ones((80, 80), dtype=bool)
    cm = change_mask(diff, 1.0, stable)
    assert float(cm.threshold_m.min()) == pytest.approx(2 * nmad(diff), rel=1e-9)
    assert cm.mask.mean() < 0.06
    fixed = change_mask(diff, 1.0, params=ChangeMaskParams(sigma_source="none", min_area_m2=0.0))
    assert fixed.mask.mean() > 0.2


def test_per_cell_sigma() -> None:
    diff = np.full((10, 10), 0.07)
    sig = np.full((10, 10), 0.01)
    sig[:, 5:] = 0.05  # imprecise half: 2 sigma = 10 cm > 7 cm
    seed_test = ChangeMaskParams(sigma_source="cell", min_area_m2=2, coherent_window_m=0.0, region_test=False)
    cm = change_mask(diff, 1.0, sigma_cell_m=sig, params=seed_test)
    assert cm.mask[:, :5].all() and not cm.mask[:, 5:].any()
    # over 5 x 5 cells the imprecise half's mean is known to 1 cm: 7 cm there is a coherent change
    assert change_mask(diff, 1.0, sigma_cell_m=sig, params=ChangeMaskParams(sigma_source="cell")).mask[2:-2].all()
    assert cm.quarter_window_cells == 0  # 1 m cells: a 2 m window is too few cells for the quarter test
    near = change_mask(diff, 1.0, sigma_cell_m=sig,
                       params=replace(seed_test, quarter_window_m=5.0))
    assert near.quarter_window_cells == 5  # column 5 then has the precise half in its window, column 7 does not
    assert near.mask[2:-2, :6].all() and not near.mask[:, 7:].any()
    with pytest.raises(ValueError, match="precision"):
        change_mask(diff, 1.0, params=ChangeMaskParams(sigma_source="cell"))
    with pytest.raises(ValueError, match="stable"):
        change_mask(diff, 1.0, np.zeros((10, 10), dtype=bool))


def test_normal_difference_on_inclined_plane() -> None:
    _rows, cols = np.mgrid[0:30, 0:30].astype(float)
    ref = cols * 1.0  # 45 degree plane on a 1 m grid
    moved = ref + 0.1
    d = normal_difference(ref, moved, (1.0, 1.0))
    assert np.allclose(d, 0.1 * math.cos(math.radians(45)))
    s = diff_stats(d)
    assert s.count == 900 and s.nmad == pytest.approx(0.0, abs=1e-12)
    assert diff_stats(np.full((2, 2), np.nan)).count == 0


def test_fast_shift_sampler_matches_reference_path() -> None:
    a = np.random.default_rng(4).normal(size=(30, 40))
    a[10, 12] = np.nan
    rows, cols = np.nonzero(np.ones_like(a, dtype=bool))
    fast = ShiftSampler(a, rows, cols, margin=2)
    for dc, dr in [(0.3, -0.2), (-1.75, 2.5), (5.5, 0.0), (-20.2, 3.1)]:  # the last grows the margin
        got = fast(dc, dr)
        want = sample_bilinear(a, (cols - dc).astype(np.float64), (rows - dr).astype(np.float64))
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
        np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)], atol=1e-12)


def _raised_block(seed: int, n: int, noise_m: float, lo: int, hi: int, rise_m: float) -> tuple[np.ndarray, np.ndarray]:
    """An n x n difference of Gaussian noise, cells [lo, hi) in both axes raised; stable beyond 10 cells of it."""
    diff = np.random.default_rng(seed).normal(0, noise_m, (n, n))
    diff[lo:hi, lo:hi] += rise_m
    stable = np.ones_like(diff, dtype=bool)
    stable[lo - 10 : hi + 10, lo - 10 : hi + 10] = False
    return diff, stable


def test_changes_just_above_5_cm_are_found_19_times_in_20() -> None:
    """0.25 m cells, 1.5 cm noise, a block moved 5.5 cm: the smoothed test finds it, noise stays unflagged."""
    diff, stable = _raised_block(5, 240, 0.015, 80, 160, 0.055)
    cm = change_mask(diff, 0.0625, stable)
    assert cm.mask[80:160, 80:160].mean() >= 0.95
    assert cm.mask[stable].mean() <= 0.02
    per_cell = change_mask(diff, 0.0625, stable, params=ChangeMaskParams(smooth_m=0.0, recall_z=0.0,
                                                                           quarter_window_m=0.0,
                                                                           coherent_window_m=0.0,
                                                                           region_test=False))
    assert per_cell.mask[80:160, 80:160].mean() < 0.8  # the seed's plain 5 cm / 2 sigma test misses many


def test_cells_with_few_points_are_left_out_of_the_comparison() -> None:
    """A cell under a quarter of the median count (a hole's edge) loses its height; the others keep theirs."""
    from types import SimpleNamespace

    from server.commands.pipeline.change import _drop_weak_cells

    height = np.full((4, 4), 1.0)
    count = np.full((4, 4), 16.0)
    count[0, 0], count[0, 1], count[3, 3] = 3.0, 4.0, 0.0
    height[3, 3] = np.nan
    surface = SimpleNamespace(array=np.stack([height, count]))
    assert _drop_weak_cells(surface, 0.25) == 1  # 3 < 0.25 x 16; 4 is not; the empty cell was no data already
    assert np.isnan(surface.array[0, 0, 0]) and surface.array[0, 0, 1] == 1.0
    assert np.isfinite(surface.array[0]).sum() == 14
    assert _drop_weak_cells(SimpleNamespace(array=np.stack([height, count])), 0.0) == 0


def test_patchy_change_of_rough_ground_moving_along_itself_is_found_whole() -> None:
    """Micro-relief moving downslope: + and - 10 cm within a metre; the quarter test finds the area whole."""
    rng = np.random.default_rng(6)
    cell = 0.25
    rows, cols = np.mgrid[0:240, 0:240] * cell
    true = np.zeros_like(rows)
    block = (slice(60, 180), slice(60, 180))
    true[block] = 0.10 * np.sin(2 * np.pi * cols[block] / 1.1) * np.sin(2 * np.pi * rows[block] / 1.3)
    diff = true + rng.normal(0, 0.015, true.shape)
    stable = np.ones_like(diff, dtype=bool)
    stable[50:190, 50:190] = False
    big = np.abs(true) > 0.05
    cm = change_mask(diff, cell * cell, stable)
    assert cm.mask[big].mean() >= 0.95
    assert cm.mask[stable].mean() <= 0.005
    assert cm.quarter_window_cells == 9  # the odd width nearest to 2 m at 0.25 m cells
    assert cm.mask[block].mean() > 0.9  # the cells in between too: the area moved
    seed_only = ChangeMaskParams(quarter_window_m=0.0, coherent_window_m=0.0, region_test=False)
    without = change_mask(diff, cell * cell, stable, params=seed_only)
    assert without.mask[big].mean() < 0.1  # each patch above 5 cm is smaller than the minimum area
    assert without.quarter_window_cells == 0


def test_quarter_test_ignores_scattered_gross_errors() -> None:
    """Five 50 cm blunders in a 2 m window stay below 0.15 of its cells (12 of 81): nothing is flagged."""
    rng = np.random.default_rng(7)
    diff = rng.normal(0, 0.01, (80, 80))
    stable = np.ones_like(diff, dtype=bool)
    for r, c in ((40, 40), (41, 43), (43, 41), (38, 39), (44, 44)):
        diff[r, c] = 0.5
    cm = change_mask(diff, 0.0625, stable)
    assert not cm.mask.any()


def test_without_a_median_the_seed_threshold_holds() -> None:
    """1 m cells take no 0.75 m median: a 4.4 cm block stays below the seed's 5 cm (5 - 3.09 sigma would be 4.1)."""
    diff, stable = _raised_block(8, 120, 0.003, 40, 80, 0.044)
    coarse = change_mask(diff, 1.0, stable)
    assert coarse.mask[40:80, 40:80].mean() < 0.05
    assert float(coarse.threshold_m.min()) == pytest.approx(0.05)
    moved = diff.copy()
    moved[40:80, 40:80] += 0.01  # 5.4 cm: found
    assert change_mask(moved, 1.0, stable).mask[40:80, 40:80].mean() > 0.9


def _foreign(seed: int, nmad_m: float, peak_m: float, n: int = 240) -> tuple[np.ndarray, ...]:
    """Correlated noise with heavy tails (3 % Student-t blunders) and a lobe with a ramped margin, 1.13 m cells.

    Returns (difference, true change, still ground, the site's stable areas: strips well away from the lobe).
    """
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    noise = ndimage.gaussian_filter(rng.standard_normal((n, n)), 1.0)
    noise *= nmad_m / nmad(noise)
    gross = rng.random((n, n)) < 0.03
    noise[gross] += rng.standard_t(2, int(gross.sum())) * 3 * nmad_m
    rr, cc = np.mgrid[0:n, 0:n]
    r = np.hypot((rr - 140) / 50.0, (cc - 130) / 70.0)
    true = peak_m * np.clip((1.0 - r) / 0.3, 0, 1)
    stable = (r > 1.25) & ((cc < 50) | (rr < 40) | (cc > 200))
    return true + noise, true, r > 1.0, stable


@pytest.mark.parametrize(("seed", "nmad_m", "peak_m"), [(2, 0.064, 0.3), (4, 0.064, 0.12), (1, 0.038, 0.3)])
def test_noisy_grids_flag_no_false_regions_and_find_the_lobe(seed: int, nmad_m: float, peak_m: float) -> None:
    """Issue #29.3 at 6.4 cm NMAD (foreign quarter scale): before, ~2.7 % of still ground in ~200 small regions
    and 32-83 % recall; with the coherent and region tests <= 2 % false area and >= 95 % recall of > 5 cm."""
    diff, true, still, stable = _foreign(seed, nmad_m, peak_m)
    cell_area = 1.13 ** 2
    big = np.abs(true) > 0.05
    before = change_mask(diff, cell_area, stable, params=ChangeMaskParams(coherent_window_m=0.0, region_test=False))
    after = change_mask(diff, cell_area, stable)
    assert before.mask[still].mean() > 0.02 and before.regions > 100
    assert after.mask[still].mean() <= 0.02
    assert after.mask[big].mean() >= 0.95
    assert after.regions < 0.2 * before.regions
    rt = after.region_test
    assert rt is not None and rt.kept >= 1
    assert rt.candidates > 10 * rt.kept  # most candidate regions were noise, and were dropped
    assert rt.z >= ChangeMaskParams().region_z and rt.stable_false_fraction <= ChangeMaskParams().max_false_fraction
    assert 1.0 <= rt.correlation_cells <= rt.coherent_window_cells ** 2  # correlated noise: > 1 cell


def test_region_test_calibrates_on_the_stable_ground_and_keeps_a_mean_zero_change() -> None:
    """Noise regions on the stable ground raise z until at most max_false_fraction of it stays flagged."""
    diff, _, _, stable = _foreign(9, 0.05, 0.0)
    cm = change_mask(diff, 1.13 ** 2, stable, params=ChangeMaskParams(max_false_fraction=0.001))
    assert cm.region_test is not None and cm.region_test.stable_false_fraction <= 0.001
    assert cm.mask[stable].mean() <= 0.001
    loose = change_mask(diff, 1.13 ** 2, stable, params=ChangeMaskParams(max_false_fraction=0.5, region_z=0.0))
    assert loose.mask[stable].mean() > 0.01  # without the test, noise is flagged
