"""Displacement vectors as GeoJSON (LineStrings start -> end, with a CRS member) and CSV, versioned."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from shared.errors import FormatError
from shared.fsutil import atomic_write_text
from shared.versions import check_version

FORMAT_NAME = "slopewatch-vectors"
FORMAT_VERSION = 1
CSV_FIELDS = ("x1_m", "y1_m", "z1_m", "x2_m", "y2_m", "z2_m", "dx_m", "dy_m", "dz_m", "magnitude_m",
              "quality", "probability", "residual_m")


def _rows(start: np.ndarray, end: np.ndarray, quality: np.ndarray, probability: np.ndarray,
          residual: np.ndarray) -> list[list[float | None]]:
    d = end - start
    mag = np.linalg.norm(d, axis=1)
    table = np.column_stack([start, end, d, mag, quality, probability, residual]).astype(np.float64).tolist()
    return [[round(v, 5) if math.isfinite(v) else None for v in row] for row in table]


def vectors_geojson(start: np.ndarray, end: np.ndarray, quality: np.ndarray, probability: np.ndarray,
                    residual: np.ndarray, epsg: int | None, meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """A GeoJSON FeatureCollection of 3D LineStrings; properties carry the components."""
    return _geojson(_rows(start, end, quality, probability, residual), epsg, meta)


def _geojson(rows: list[list[float | None]], epsg: int | None, meta: dict[str, Any] | None) -> dict[str, Any]:
    """The FeatureCollection of rows as _rows makes them."""
    feats = []
    for row in rows:
        props = dict(zip(CSV_FIELDS[6:], row[6:], strict=True))
        feats.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": [row[0:3], row[3:6]]},
                      "properties": props})
    doc: dict[str, Any] = {"type": "FeatureCollection", "format": FORMAT_NAME, "format_version": FORMAT_VERSION,
                           "meta": meta or {}, "features": feats}
    if epsg is not None:
        doc["crs"] = {"type": "name", "properties": {"name": f"urn:ogc:def:crs:EPSG::{epsg}"}}
    return doc


def write_vectors(directory: str | Path, stem: str, start: np.ndarray, end: np.ndarray, quality: np.ndarray,
                  probability: np.ndarray, residual: np.ndarray, epsg: int | None,
                  meta: dict[str, Any] | None = None) -> tuple[Path, Path]:
    """Write STEM.geojson and STEM.csv atomically; returns both paths."""
    folder = Path(directory)
    folder.mkdir(parents=True, exist_ok=True)
    gj = folder / f"{stem}.geojson"
    rows = _rows(start, end, quality, probability, residual)  # once for both files
    atomic_write_text(gj, json.dumps(_geojson(rows, epsg, meta), allow_nan=False))
    buf = io.StringIO()
    buf.write(f"# {FORMAT_NAME} {FORMAT_VERSION}" + (f" EPSG:{epsg}" if epsg else "") + "\n")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_FIELDS)
    for row in rows:
        w.writerow(["" if v is None else v for v in row])
    path_csv = folder / f"{stem}.csv"
    atomic_write_text(path_csv, buf.getvalue())
    return gj, path_csv


def read_vectors_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Read a vectors CSV back into columns; refuses other formats and newer versions."""
    text = Path(path).read_text(encoding="utf-8").splitlines()
    if not text or not text[0].startswith(f"# {FORMAT_NAME} "):
        raise FormatError(str(path), "header", f"not a {FORMAT_NAME} file")
    try:
        version = int(text[0].split()[2])
    except (IndexError, ValueError):
        raise FormatError(str(path), "header", f"no format version after {FORMAT_NAME}") from None
    check_version(version, str(path), FORMAT_VERSION)
    reader = csv.DictReader(text[1:])
    cols: dict[str, list[float]] = {k: [] for k in CSV_FIELDS}
    for row in reader:
        for k in CSV_FIELDS:
            cols[k].append(float(row[k]) if row[k] != "" else float("nan"))
    return {k: np.asarray(v) for k, v in cols.items()}
