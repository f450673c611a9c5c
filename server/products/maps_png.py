"""False-colour PNG maps of change grids: colour bar, scale bar, metric axes, title with the date (Agg)."""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from shared.fsutil import atomic_write_bytes

FORMAT_TAG = "slopewatch-map-png 1"


def _nice_length(span_m: float) -> float:
    """A round scale-bar length near a fifth of the span (1, 2, 5 x 10^k)."""
    target = max(span_m / 5.0, 1e-9)
    power = 10 ** math.floor(math.log10(target))
    for step in (5, 2, 1):
        if step * power <= target:
            return float(step * power)
    return float(power)


def render_map_png(array: np.ndarray, transform: Sequence[float], title: str, date_utc: str,
                   units: str = "m", cmap: str = "RdBu_r", symmetric: bool = True,
                   limits: tuple[float, float] | None = None,
                   vectors: tuple[np.ndarray, np.ndarray] | None = None, axis_labels: tuple[str, str] = (
                       "Easting (m)", "Northing (m)")) -> bytes:
    """PNG bytes of a grid (NaN transparent) with optional arrows (start xy (N, 2), delta xy (N, 2))."""
    a, _, c, _, e, f = (float(v) for v in transform[:6])
    rows, cols = array.shape
    extent = (c, c + a * cols, f + e * rows, f)
    finite = array[np.isfinite(array)]
    if limits is not None:
        vmin, vmax = limits
    elif finite.size == 0:
        vmin, vmax = -1.0, 1.0
    elif symmetric:
        m = float(np.percentile(np.abs(finite), 98)) or 1e-3
        vmin, vmax = -m, m
    else:
        vmin, vmax = float(np.percentile(finite, 2)), float(np.percentile(finite, 98))
        if vmax <= vmin:
            vmax = vmin + 1e-3
    fig = Figure(figsize=(8, 6.5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    img = ax.imshow(np.ma.masked_invalid(array), extent=extent, origin="upper", cmap=cmap, vmin=vmin, vmax=vmax,
                    interpolation="nearest")
    bar = fig.colorbar(img, ax=ax, shrink=0.85)
    bar.set_label(units)
    if vectors is not None and len(vectors[0]):
        start, delta = vectors
        ax.quiver(start[:, 0], start[:, 1], delta[:, 0], delta[:, 1], angles="xy", color="k", width=0.003)
    ax.set_xlabel(axis_labels[0])
    ax.set_ylabel(axis_labels[1])
    ax.set_title(f"{title}\n{date_utc}")
    ax.ticklabel_format(useOffset=False, style="plain")
    span = abs(extent[1] - extent[0])
    length = _nice_length(span)
    x0 = extent[0] + 0.05 * span
    y_lo, y_hi = min(extent[2], extent[3]), max(extent[2], extent[3])
    rows_down = e > 0  # slope-frame grids: v grows with the row (down the dip), so draw it downwards
    y0 = (y_hi - 0.05 * (y_hi - y_lo)) if rows_down else (y_lo + 0.05 * (y_hi - y_lo))
    ax.plot([x0, x0 + length], [y0, y0], color="k", linewidth=4, solid_capstyle="butt")
    ax.text(x0 + length / 2, y0 - (0.015 if rows_down else -0.015) * (y_hi - y_lo), f"{length:g} m",
            ha="center", va="bottom", fontsize=9)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim((y_hi, y_lo) if rows_down else (y_lo, y_hi))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": FORMAT_TAG, "Title": title})
    return buf.getvalue()


def write_map_png(path: str | Path, array: np.ndarray, transform: Sequence[float], title: str, date_utc: str,
                  **kwargs: object) -> Path:
    """Render and write a map atomically; returns the path."""
    data = render_map_png(array, transform, title, date_utc, **kwargs)  # type: ignore[arg-type]
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, data)
    return Path(path)
