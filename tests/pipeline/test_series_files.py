"""Series files: CSV/JSON written atomically with a format version, newer refused, PNG plot."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from server.products.series_files import read_series_json, write_series, write_series_png
from shared.errors import FormatError


def test_series_round_trip_and_version(tmp_path: Path) -> None:
    rows = [{"time_utc": "2026-05-05T10:00:00Z", "point": "lobe1-1", "dx_m": 0.1, "dy_m": float("nan"),
             "dz_m": np.float64(-0.02), "magnitude_m": 0.12, "count": np.int64(7), "gross_error": np.bool_(True)}]
    csv_path, json_path = write_series(tmp_path, "s", rows, meta={"site_id": "x"})
    doc = read_series_json(json_path)
    r = doc["rows"][0]
    assert r["dy_m"] is None and r["dz_m"] == -0.02 and r["count"] == 7 and r["gross_error"] is True
    lines = csv_path.read_text().splitlines()
    assert lines[0] == "# slopewatch-series 1" and lines[1].startswith("time_utc,point,dx_m")
    json_path.write_text(json.dumps({**doc, "format_version": 2}))
    with pytest.raises(FormatError, match="newer"):
        read_series_json(json_path)
    json_path.write_text(json.dumps({"format": "other"}))
    with pytest.raises(FormatError, match="expected"):
        read_series_json(json_path)


def test_series_png(tmp_path: Path) -> None:
    t = list(range(10))
    p = write_series_png(tmp_path / "s.png", {"lobe1-1": (t, [0.01 * x for x in t], [0.01 * x for x in t])}, "t")
    assert p.read_bytes()[:4] == b"\x89PNG"
