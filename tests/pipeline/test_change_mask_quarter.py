"""The quarter test's window percentile by counting equals scipy's percentile filter compared with the level."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from server.pipeline.change_mask import percentile_above


@pytest.mark.parametrize(("size", "percentile"), [(7, 85.0), (6, 85.0), (5, 75.0), (9, 100.0), (3, 0.0),
                                                  (1, 50.0), (11, 99.0)])
def test_counting_gives_the_percentile_filter(size: int, percentile: float) -> None:
    rng = np.random.default_rng(size)
    ratio = rng.uniform(0.0, 0.95, (57, 83)) + 2.0 * (rng.uniform(size=(57, 83)) < 0.01)  # sparse cells above
    ratio[10:20, 30:45] = 1.0 + rng.uniform(0.0, 1.0, (10, 15))  # a coherent patch above the level
    ratio[5, 5] = 1.0  # exactly at the level: not above it
    want = ndimage.percentile_filter(ratio, percentile, size=size, mode="constant") > 1.0
    got = percentile_above(ratio, percentile, size, 1.0)
    np.testing.assert_array_equal(got, want)
    assert want.any() and not want.all()


def test_nan_takes_the_filter_itself() -> None:
    ratio = np.ones((20, 20)) * 2.0
    ratio[3, 3] = np.nan
    got = percentile_above(ratio, 85.0, 5, 1.0)
    np.testing.assert_array_equal(got, ndimage.percentile_filter(ratio, 85.0, size=5, mode="constant") > 1.0)
