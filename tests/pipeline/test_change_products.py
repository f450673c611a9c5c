"""Change products: vectors GeoJSON/CSV round trip and versioning, PNG maps with colour bar and scale."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from server.products.maps_png import _nice_length, write_map_png
from server.products.vectors import read_vectors_csv, write_vectors
from shared.errors import FormatError


def test_vectors_round_trip_and_version(tmp_path: Path) -> None:
    start = np.array([[600000.0, 5100000.0, 1500.0], [600001.0, 5100002.0, 1501.0]])
    end = start + np.array([[0.1, -0.2, 0.05], [0.0, 0.3, -0.1]])
    q, p, r = np.array([1.4, 1.2]), np.array([0.9, 0.8]), np.array([0.01, np.nan])
    gj, csv_path = write_vectors(tmp_path, "v", start, end, q, p, r, 32632, meta={"method": "test"})
    doc = json.loads(gj.read_text())
    assert doc["format_version"] == 1 and doc["crs"]["properties"]["name"] == "urn:ogc:def:crs:EPSG::32632"
    f0 = doc["features"][0]
    assert f0["geometry"]["coordinates"][0] == [600000.0, 5100000.0, 1500.0]
    assert f0["properties"]["magnitude_m"] == pytest.approx(np.linalg.norm([0.1, -0.2, 0.05]), abs=1e-5)
    assert doc["features"][1]["properties"]["residual_m"] is None
    cols = read_vectors_csv(csv_path)
    np.testing.assert_allclose(cols["dz_m"], [0.05, -0.1])
    assert np.isnan(cols["residual_m"][1])
    text = csv_path.read_text().replace("slopewatch-vectors 1", "slopewatch-vectors 9", 1)
    csv_path.write_text(text)
    with pytest.raises(FormatError, match="newer"):
        read_vectors_csv(csv_path)
    (tmp_path / "x.csv").write_text("a,b\n1,2\n")
    with pytest.raises(FormatError, match="not a"):
        read_vectors_csv(tmp_path / "x.csv")


def test_map_png_has_content_and_size(tmp_path: Path) -> None:
    arr = np.outer(np.linspace(-0.1, 0.1, 40), np.ones(60))
    arr[0:5, 0:5] = np.nan
    p = write_map_png(tmp_path / "m.png", arr, (0.5, 0, 1000.0, 0, -0.5, 2000.0), "Change", "2026-05-05T10:00:00Z",
                      vectors=(np.array([[1010.0, 1990.0]]), np.array([[0.5, 0.2]])))
    img = Image.open(p)
    assert img.size == (800, 650) and img.info.get("Software", "").startswith("slopewatch-map-png")
    px = np.asarray(img.convert("RGB"))
    assert len(np.unique(px.reshape(-1, 3), axis=0)) > 50  # colours of the ramp and the bar
    assert _nice_length(37.0) == 5.0 and _nice_length(130.0) == 20.0 and _nice_length(0.9) == 0.1
