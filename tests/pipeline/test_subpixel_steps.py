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
