"""The vectors files' rows: every value rounded to 5 decimals as Python's round does, non-finite ones empty."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from server.products.vectors import _rows, read_vectors_csv, write_vectors


def one_at_a_time(start: np.ndarray, end: np.ndarray, *cols: np.ndarray) -> list[list[float | None]]:
    """The rows by their definition, one value at a time."""
    out = []
    for i in range(len(start)):
        d = end[i] - start[i]
        vals = [*start[i], *end[i], *d, float(np.linalg.norm(d)), *(c[i] for c in cols)]
        out.append([round(float(v), 5) if math.isfinite(float(v)) else None for v in vals])
    return out


def sample(n: int) -> tuple[np.ndarray, ...]:
    """Vectors with NaN and infinite qualities, probabilities and residuals mixed in."""
    rng = np.random.default_rng(3)
    start = rng.normal(size=(n, 3)) * 500.0
    end = start + rng.normal(size=(n, 3)) * 0.2
    quality, probability, residual = rng.random(n), rng.random(n).astype(np.float32), rng.random(n)
    quality[::7] = np.inf
    residual[::5] = np.nan
    end[3] = np.nan
    return start, end, quality, probability, residual


def test_rows_equal_their_definition_with_non_finite_values() -> None:
    start, end, *cols = sample(500)
    rows = _rows(start, end, *cols)
    assert rows == one_at_a_time(start, end, *cols)
    assert rows[3][3] is None and rows[3][9] is None and rows[0][10] is None and rows[0][12] is None
    assert all(type(v) is float for v in rows[1])


def test_written_csv_reads_back_to_the_rounded_values(tmp_path: Path) -> None:
    start, end, quality, probability, residual = sample(40)
    _, csv_path = write_vectors(tmp_path, "vectors_t", start, end, quality, probability, residual, epsg=2056)
    back = read_vectors_csv(csv_path)
    np.testing.assert_array_equal(back["x1_m"], np.round(start[:, 0], 5))
    assert np.isnan(back["residual_m"][0]) and np.isnan(back["quality"][0])
    assert np.isnan(back["magnitude_m"][3])
