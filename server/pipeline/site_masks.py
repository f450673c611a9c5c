"""Stable-ground and area-of-interest masks on a grid from the site's image polygons (site.toml).

A cell is stable when every camera that sees its world point sees it inside one of that camera's stable
polygons (conservative: one camera's doubt is enough to leave a cell out of co-registration), and at least
one camera sees it. A cell is of interest when any camera sees it inside an area-of-interest polygon.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.path import Path as PolyPath

from server.pipeline.grid import BoolArray, FloatArray
from shared.geometry.camera import Camera


def _inside_any(uv: FloatArray, polygons: Sequence[Sequence[tuple[float, float]]]) -> BoolArray:
    hit = np.zeros(len(uv), dtype=bool)
    ok = np.all(np.isfinite(uv), axis=1)
    for poly in polygons:
        hit[ok] |= PolyPath(np.asarray(poly, dtype=np.float64)).contains_points(uv[ok])
    return hit


def polygon_masks(world_m: FloatArray, cameras: Mapping[str, Camera],
                  stable: Mapping[str, Sequence[Sequence[tuple[float, float]]]],
                  interest: Mapping[str, Sequence[Sequence[tuple[float, float]]]]) -> tuple[BoolArray, BoolArray]:
    """(stable, interest) flags for world points (N, 3) from per-camera pixel polygons."""
    n = len(world_m)
    seen_any = np.zeros(n, dtype=bool)
    stable_all = np.ones(n, dtype=bool)
    interest_any = np.zeros(n, dtype=bool)
    for key, cam in cameras.items():
        uv = cam.project(world_m)
        w, h = cam.model.width_px, cam.model.height_px
        seen = np.all(np.isfinite(uv), axis=1) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= w - 1) & (
            uv[:, 1] <= h - 1)
        seen_any |= seen
        st = _inside_any(uv, stable.get(key, ()))
        stable_all &= ~seen | st
        interest_any |= seen & _inside_any(uv, interest.get(key, ()))
    return seen_any & stable_all, interest_any
