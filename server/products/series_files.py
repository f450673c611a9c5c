"""Time-series files: series CSV and JSON (versioned) and PNG plots; point series read from CSV; velocity.csv."""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import NDArray

from shared.errors import FormatError, SlopewatchError
from shared.fsutil import atomic_write_bytes, atomic_write_text
from shared.versions import document_version

FloatArray = NDArray[np.float64]
FORMAT_NAME = "slopewatch-series"
FORMAT_VERSION = 1
COLUMNS = ("time_utc", "point", "dx_m", "dy_m", "dz_m", "magnitude_m", "sigma_m", "count",
           "smoothed_m", "smoothed_sigma_m", "gross_error", "velocity_m_per_day", "velocity_sigma_m_per_day",
           "acceleration_m_per_day2", "acceleration_sigma_m_per_day2")


def _clean(v: Any) -> Any:
    """JSON/CSV-ready: NaN to None, floats to 9 significant digits (an acceleration of 5e-05 m/day^2 keeps its)."""
    if isinstance(v, float | np.floating):
        return None if not np.isfinite(v) else float(f"{float(v):.9g}")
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
    return _save_plot(path, fig, ax, title, "days since the reference epoch", "displacement |dF| (m)",
                      bool(series), 8)


def _save_plot(path: str | Path, fig: Figure, ax: Any, title: str, xlabel: str, ylabel: str, legend: bool,
               legend_size: int) -> Path:
    """Label, grid and legend a series plot, and write it as PNG atomically."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if legend:
        ax.legend(fontsize=legend_size)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": f"{FORMAT_NAME}-png {FORMAT_VERSION}"})
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


INPUT_COLUMNS = ("time", "point", "east", "north", "up")
INPUT_OPTIONAL = ("sigma",)
COMPONENTS = ("east", "north", "up")
VELOCITY_COLUMNS = ("time", "point", "component", "velocity_m_per_day", "velocity_sigma_m_per_day",
                    "acceleration_m_per_day2", "acceleration_sigma_m_per_day2")


@dataclass(frozen=True)
class PointSeries:
    """One point's series from a file: UTC times, east/north/up (m, NaN where empty) and sigma (m, NaN: none)."""

    point: str
    times: tuple[datetime, ...]
    enu_m: FloatArray
    sigma_m: FloatArray
    rows: tuple[int, ...]


def _bad(path: str, where: str, problem: str) -> SlopewatchError:
    """An error naming the file, the row (and column) and what is wrong."""
    return SlopewatchError(f"{path}: {where}: {problem}")


def _cell_float(path: str, line: int, column: str, text: str, *, positive: bool = False) -> float:
    """A number from a CSV cell (empty: NaN), or an error naming the file, row and column."""
    if text.strip() == "":
        return math.nan
    try:
        value = float(text)
    except ValueError:
        raise _bad(path, f"row {line}, column {column}", f"{text!r} is not a number (metres)") from None
    if not math.isfinite(value) or (positive and value <= 0):
        want = "a positive finite number (metres)" if positive else "a finite number (metres)"
        raise _bad(path, f"row {line}, column {column}", f"{text!r}: expected {want}")
    return value


def _cell_time(path: str, line: int, text: str) -> datetime:
    """An ISO 8601 time with a time zone, as UTC."""
    try:
        t = datetime.fromisoformat(text.strip().replace("Z", "+00:00"))
    except ValueError:
        raise _bad(path, f"row {line}, column time",
                          f"{text!r} is not an ISO 8601 time (e.g. 2026-05-01T10:00:00Z)") from None
    if t.tzinfo is None:
        raise _bad(path, f"row {line}, column time", f"{text!r} has no time zone (add Z for UTC)")
    return t.astimezone(UTC)


def read_point_series_csv(path: str | Path) -> list[PointSeries]:
    """Read a CSV of time, point, east, north, up (m) and optional sigma (m); '#' lines are comments.

    Refuses a missing or unknown column, a bad number or time (naming the row and column), a row with no
    coordinate at all, a point measured twice at one time and a point with sigma on some rows only. Points keep
    the file's order, rows their time order.
    """
    name = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise _bad(name, "file", f"cannot read: {exc}") from None
    lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise _bad(name, "header", f"empty; expected the columns {', '.join(INPUT_COLUMNS)}[, sigma]")
    reader = csv.reader([ln for _, ln in lines])
    header = [h.strip() for h in next(reader)]
    missing = [c for c in INPUT_COLUMNS if c not in header]
    unknown = [c for c in header if c not in INPUT_COLUMNS + INPUT_OPTIONAL]
    if missing or unknown or len(set(header)) != len(header):
        what = (f"missing {missing}" if missing else "") + (f" unknown {unknown}" if unknown else "")
        raise _bad(name, f"row {lines[0][0]} (header)",
                          f"{what.strip() or 'a column twice'}; expected {', '.join(INPUT_COLUMNS)}[, sigma]")
    col = {c: header.index(c) for c in header}
    by_point: dict[str, list[tuple[datetime, float, float, float, float, int]]] = {}
    for (line, _), cells in zip(lines[1:], reader, strict=True):
        if len(cells) != len(header):
            raise _bad(name, f"row {line}", f"{len(cells)} cells, the header has {len(header)}")
        point = cells[col["point"]].strip()
        if not point:
            raise _bad(name, f"row {line}, column point", "empty")
        t = _cell_time(name, line, cells[col["time"]])
        enu = [_cell_float(name, line, c, cells[col[c]]) for c in COMPONENTS]
        if all(math.isnan(v) for v in enu):
            raise _bad(name, f"row {line}", "east, north and up are all empty")
        sig = _cell_float(name, line, "sigma", cells[col["sigma"]], positive=True) if "sigma" in col else math.nan
        by_point.setdefault(point, []).append((t, enu[0], enu[1], enu[2], sig, line))
    out: list[PointSeries] = []
    for point, recs in by_point.items():
        recs.sort(key=lambda r: r[0])
        for a, b in itertools.pairwise(recs):
            if a[0] == b[0]:
                raise _bad(name, f"rows {a[5]} and {b[5]}", f"point {point!r} twice at {a[0].isoformat()}")
        given = [math.isfinite(r[4]) for r in recs]
        if any(given) and not all(given):
            rows = [r[5] for r, g in zip(recs, given, strict=True) if not g]
            raise _bad(name, f"row {rows[0]}, column sigma", f"empty, but point {point!r} has sigma on other rows "
                       f"(sigma given on some rows only: give it on every row of a point or on none)")
        out.append(PointSeries(point=point, times=tuple(r[0] for r in recs),
                               enu_m=np.array([r[1:4] for r in recs], dtype=np.float64),
                               sigma_m=np.array([r[4] for r in recs], dtype=np.float64),
                               rows=tuple(r[5] for r in recs)))
    if not out:
        raise _bad(name, "rows", "no data rows after the header")
    return out


def write_velocity_csv(path: str | Path, rows: Sequence[Mapping[str, Any]]) -> Path:
    """velocity.csv: VELOCITY_COLUMNS, one row per time, point and component; empty cells where no estimate."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(VELOCITY_COLUMNS)
    for r in rows:
        cells = [_clean(r.get(k)) for k in VELOCITY_COLUMNS]
        w.writerow(["" if c is None else c for c in cells])
    atomic_write_text(path, buf.getvalue())
    return Path(path)


def write_velocity_png(path: str | Path, series: Mapping[str, tuple[Sequence[float], Mapping[str, tuple[
        Sequence[float], Sequence[float]]]]], title: str) -> Path:
    """Velocity per point and component against days, with the 1.96-sigma band (m/day)."""
    fig = Figure(figsize=(8, 4.5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for name, (t, comps) in series.items():
        for comp, (vel, sig) in comps.items():
            v, s = np.asarray(vel, dtype=np.float64), np.asarray(sig, dtype=np.float64)
            line = ax.plot(t, v, label=f"{name} {comp}")[0]
            ax.fill_between(t, v - 1.96 * s, v + 1.96 * s, color=line.get_color(), alpha=0.2, linewidth=0)
    return _save_plot(path, fig, ax, title, "days since the first epoch", "velocity (m/day), 95 % band",
                      bool(series), 7)
