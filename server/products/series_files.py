"""Time-series files at virtual points: CSV and JSON (versioned) and a PNG plot."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from shared.errors import FormatError
from shared.fsutil import atomic_write_bytes, atomic_write_text
from shared.versions import document_version

FORMAT_NAME = "slopewatch-series"
FORMAT_VERSION = 1
COLUMNS = ("time_utc", "point", "dx_m", "dy_m", "dz_m", "magnitude_m", "sigma_m", "count",
           "smoothed_m", "smoothed_sigma_m", "gross_error", "velocity_m_per_day", "velocity_sigma_m_per_day",
           "acceleration_m_per_day2", "acceleration_sigma_m_per_day2")


def _clean(v: Any) -> Any:
    if isinstance(v, float | np.floating):
        return None if not np.isfinite(v) else round(float(v), 6)
    if isinstance(v, np.integer | np.bool_):
        return v.item()
    return v


def write_series(directory: str | Path, stem: str, rows: Sequence[dict[str, Any]],
                 meta: dict[str, Any] | None = None) -> tuple[Path, Path]:
    """Write STEM.csv and STEM.json (rows keyed by COLUMNS) atomically."""
    folder = Path(directory)
    folder.mkdir(parents=True, exist_ok=True)
    clean = [{k: _clean(r.get(k)) for k in COLUMNS} for r in rows]
    doc = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "meta": meta or {}, "rows": clean}
    pj = folder / f"{stem}.json"
    atomic_write_text(pj, json.dumps(doc, indent=1, allow_nan=False))
    buf = io.StringIO()
    buf.write(f"# {FORMAT_NAME} {FORMAT_VERSION}\n")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in clean:
        w.writerow(["" if r[k] is None else r[k] for k in COLUMNS])
    pc = folder / f"{stem}.csv"
    atomic_write_text(pc, buf.getvalue())
    return pc, pj


def read_series_json(path: str | Path) -> dict[str, Any]:
    """Read a series JSON; refuses other formats and newer versions."""
    doc = json.loads(Path(path).read_text(encoding="utf-8"))
    if doc.get("format") != FORMAT_NAME:
        raise FormatError(str(path), "format", f"expected {FORMAT_NAME}")
    document_version(doc, str(path), FORMAT_VERSION)
    return dict(doc)


def write_series_png(path: str | Path, series: Mapping[str, tuple[Sequence[float], Sequence[float],
                                                                   Sequence[float]]], title: str) -> Path:
    """Plot magnitude (dots) and smoothed magnitude (line) against days for each point."""
    fig = Figure(figsize=(8, 4.5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for name, (t, raw, smooth) in series.items():
        line = ax.plot(t, smooth, label=name)[0]
        ax.plot(t, raw, "o", ms=3, color=line.get_color(), alpha=0.5)
    ax.set_xlabel("days since the reference epoch")
    ax.set_ylabel("displacement |dF| (m)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if series:
        ax.legend(fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": f"{FORMAT_NAME}-png {FORMAT_VERSION}"})
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)
