"""The shift's spread over parts of the grid: each part fitted with the whole grid's slopes and one padded DEM
gives what fitting each part alone (fit_nuth_kaab with the part as its stable mask) gives."""

from __future__ import annotations

import math

import numpy as np

from server.pipeline.grid import ShiftSampler
from server.pipeline.nuth_kaab import CoregistrationError, fit_nuth_kaab, tile_spread_px
from tests.pipeline.test_coreg_significance import _pair


def _parts_alone(ref: np.ndarray, dem: np.ndarray, stable: np.ndarray | None) -> tuple[float, float, int]:
    rows, cols = ref.shape
    ests = []
    for i in range(3):
        for j in range(3):
            part = np.zeros(ref.shape, bool)
            part[i * rows // 3:(i + 1) * rows // 3, j * cols // 3:(j + 1) * cols // 3] = True
            if stable is not None:
                part &= stable
            try:
                f = fit_nuth_kaab(ref, dem, part)
            except CoregistrationError:
                continue
            ests.append((f.x_px, f.y_px))
    if len(ests) < 3:
        return math.nan, math.nan, len(ests)
    se = np.asarray(ests).std(axis=0, ddof=1) / math.sqrt(len(ests))
    return float(se[0]), float(se[1]), len(ests)


def test_parts_share_slopes_and_padding_with_the_same_result() -> None:
    ref, dem = _pair("warp", (1.3, -0.7))
    stable = np.ones(ref.shape, bool)
    stable[:, :60] = False  # one column of parts has too little stable ground to be fitted
    fit = fit_nuth_kaab(ref, dem, stable)
    got = tile_spread_px(ref, dem, stable, fit)
    assert got == _parts_alone(ref, dem, stable)
    assert got[2] == 6 and got[0] > 0 and got[1] > 0
    assert tile_spread_px(ref, dem, None, fit) == _parts_alone(ref, dem, None)


def test_a_sampler_at_other_cells_shares_the_padding() -> None:
    a = np.random.default_rng(1).normal(size=(25, 35))
    a[4, 7] = np.nan
    rows, cols = np.nonzero(np.ones_like(a, dtype=bool))
    whole = ShiftSampler(a, rows, cols, margin=2)
    pick = np.arange(0, rows.size, 7)
    part = whole.at(rows[pick], cols[pick])
    for dc, dr in [(0.3, -0.2), (-1.75, 2.5), (-9.2, 3.1)]:  # the last grows the part's margin
        np.testing.assert_array_equal(part(dc, dr), ShiftSampler(a, rows[pick], cols[pick])(dc, dr))
    np.testing.assert_array_equal(whole(0.3, -0.2)[pick], part(0.3, -0.2))
