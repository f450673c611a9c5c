"""Colour-blind-safe colour maps for the map overlays and their legends, and the alert level colours.

cividis (Nuñez, Anderton & Renslow 2018, PLOS ONE 13(7)) is perceptually uniform and readable with red-green
colour blindness: magnitudes. PuOr (ColorBrewer, marked colour-blind safe) diverges from white: signed
differences. Level colours are Okabe & Ito's palette, each with a text label beside it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np
from numpy.typing import NDArray

LEVEL_COLOURS = {"none": "#0072B2", "attention": "#F0E442", "alert": "#E69F00", "alarm": "#D55E00"}


@cache
def lut(name: str) -> NDArray[np.uint8]:
    """A 256 x 3 RGB lookup table of a matplotlib colour map."""
    from matplotlib import colormaps

    table = colormaps[name](np.linspace(0.0, 1.0, 256))[:, :3]
    return np.asarray(np.round(table * 255.0), np.uint8)


@dataclass(frozen=True)
class Legend:
    """A colour bar: the map name, its value range with unit, and CSS gradient stops."""

    title: str
    colormap: str
    vmin: float
    vmax: float
    unit: str

    def stops(self, n: int = 9) -> list[str]:
        """CSS colours from vmin to vmax."""
        table = lut(self.colormap)
        rows = [table[round(i * 255 / (n - 1))] for i in range(n)]
        return ["#" + "".join(f"{int(c):02x}" for c in row) for row in rows]

    def ticks(self, n: int = 5) -> list[str]:
        """Labels at equal steps from vmin to vmax (in the legend's unit)."""
        return [f"{self.vmin + (self.vmax - self.vmin) * i / (n - 1):.3g}" for i in range(n)]

    def gradient(self) -> str:
        """The CSS linear-gradient of the bar."""
        return f"linear-gradient(to right, {', '.join(self.stops())})"


def colourise(values: NDArray[np.float64], cmap: str, vmin: float, vmax: float,
              alpha: int = 210) -> NDArray[np.uint8]:
    """RGBA image of values on a colour map between vmin and vmax; NaN is transparent."""
    finite = np.isfinite(values)
    span = vmax - vmin if vmax > vmin else 1.0
    idx = np.clip(np.round((np.nan_to_num(values, nan=vmin) - vmin) / span * 255.0), 0, 255).astype(np.intp)
    rgba = np.zeros((*values.shape, 4), np.uint8)
    rgba[..., :3] = lut(cmap)[idx]
    rgba[..., 3] = np.where(finite, alpha, 0)
    return rgba


def robust_range(values: NDArray[np.float64], symmetric: bool) -> tuple[float, float]:
    """The colour range: the 98th percentile of |values| (symmetric about 0) or 0 .. the 98th percentile."""
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return (-1.0, 1.0) if symmetric else (0.0, 1.0)
    top = float(np.percentile(np.abs(finite), 98.0))
    top = top if top > 0 else 1e-3
    return (-top, top) if symmetric else (0.0, top)
