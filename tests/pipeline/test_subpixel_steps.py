"""The refinement's stop test by counting steps: whenever it decides, it decides as the quantile of the steps
compared with the tolerance does; close calls are left to the quantile."""

from __future__ import annotations

import numpy as np
import pytest

from server.pipeline.subpixel import STEP_QUANTILE, _step_below


@pytest.mark.parametrize("seed", range(6))
def test_counting_agrees_with_the_quantile(seed: int) -> None:
    rng = np.random.default_rng(seed)
    tol = 0.01
    decided = 0
    for scale in (0.001, 0.005, 0.008, 0.0095, 0.01, 0.0105, 0.012, 0.03):
        for size in (1, 2, 9, 10, 11, 500):
            last = np.abs(rng.normal(0.0, scale, size)).astype(np.float32)
            ok = rng.uniform(size=size) < 0.9
            if seed % 2:  # steps piled up right at the tolerance, the close call
                last[: size // 2] = np.float32(tol)
            got = _step_below(last, ok, tol)
            want = (float(np.quantile(last[ok], STEP_QUANTILE)) if ok.any() else 0.0) < tol
            if got is not None:
                decided += 1
                assert got == want, (scale, size, got, want)
    assert decided >= 8  # it does decide (the real chunks have 10^5 steps: nearly always)


def _shifted_by_copies(d: np.ndarray, t1: np.ndarray, t2: np.ndarray, sigma: np.ndarray, good: np.ndarray,
                       shift: int) -> tuple[np.ndarray, ...]:
    """The side windows by whole shifted copies (out[y, x] = a[y + oy, x + ox], fill outside), as defined."""
    def moved(a: np.ndarray, oy: int, ox: int, fill: float) -> np.ndarray:
        out = np.full_like(a, fill)
        h, w = a.shape
        out[max(0, -oy):h - max(0, oy), max(0, -ox):w - max(0, ox)] = a[max(0, oy):h + min(0, oy),
                                                                        max(0, ox):w + min(0, ox)]
        return out

    own = np.where(good, sigma, np.inf).astype(np.float32)
    best, d_out, s_out, g_out = own.copy(), d.copy(), sigma.copy(), good.copy()
    choice = np.full(d.shape, -1, np.int8)
    for k, (ry, rx) in enumerate(((0, -1), (0, 1), (-1, 0), (1, 0))):
        oy, ox = ry * shift, rx * shift
        cs = moved(own, oy, ox, np.inf)
        better = cs < np.float32(0.5) * best
        plane = d - t1 * np.float32(ox) if ox else d - t2 * np.float32(oy)
        np.copyto(d_out, moved(plane, oy, ox, np.nan), where=better)
        np.copyto(s_out, cs, where=better)
        np.copyto(best, cs, where=better)
        choice[better] = k
        g_out |= better
    return d_out, s_out, g_out, choice


def test_side_windows_on_views_are_the_shifted_copies() -> None:
    from server.pipeline.subpixel import _shifted_windows

    rng = np.random.default_rng(3)
    shape = (40, 57)
    d, t1, t2 = (rng.normal(0, 1, shape).astype(np.float32) for _ in range(3))
    sigma = np.exp(rng.normal(-2.5, 1.0, shape)).astype(np.float32)  # some neighbours twice as precise
    good = rng.uniform(size=shape) < 0.85
    got = _shifted_windows(d, t1, t2, sigma, good, 3)
    want = _shifted_by_copies(d, t1, t2, sigma, good, 3)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    assert (got[3] >= 0).mean() > 0.1  # side windows were taken
