"""The map of one epoch in the site's metric frame: downsampled colour overlays, arrows, virtual points, figures.

The rasters are full-resolution GeoTIFFs (tens of MB at 21 MP); the browser gets PNG overlays at most
OVERLAY_MAX_PX on a side (NaN-aware area mean), made once per product file (keyed by its SHA-256) and kept in
memory. Coordinates are those of the change products' grid: the slope frame (u along strike, v down the dip)
when the change stage compared slope grids, map Easting/Northing otherwise; world-coordinate vectors and
virtual points are carried into that frame with the epoch's surface.json slope frame.
"""

from __future__ import annotations

import io
import json
import os
import threading
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import select
from sqlalchemy.orm import Session

from server.alerts.decision import LEVELS
from server.context import ServerContext
from server.db.models import Epoch, Product, SeriesValue
from server.web.colours import LEVEL_COLOURS, Legend, colourise, robust_range
from shared.errors import SlopewatchError

OVERLAY_MAX_PX = 1024
VECTOR_MAX = 4000  # arrows sent to the browser (a thinned sample beyond this)
DIFFERENCE = "change/difference.tif"
DISPLACEMENT = "change/displacement.tif"
MASK = "change/change_mask.tif"
VECTORS = "change/vectors_relaxation.geojson"
REPORT = "change/report.json"
SURFACE_JSON = "surface/surface.json"
LAYERS: dict[str, tuple[str, str]] = {  # layer -> (title, colour map); products by frame in _layer_product
    "background": ("Orthoimage", ""),
    "difference": ("Surface change along the normal", "PuOr"),
    "displacement": ("Displacement magnitude (2 x 2 m medians)", "cividis"),
    "mask": ("Change mask outline", ""),
    "precision": ("Surface precision (1 sigma)", "viridis"),
}


@dataclass(frozen=True)
class Overlay:
    """One image layer: PNG bytes, where it lies in the frame, and its legend (None for pictures)."""

    png: bytes
    bounds: tuple[tuple[float, float], tuple[float, float]]  # ((y_min, x_min), (y_max, x_max))
    legend: Legend | None
    full_shape: tuple[int, int]
    shape: tuple[int, int]


@dataclass
class MapDoc:
    """Everything the map page shows for one epoch."""

    epoch_id: int
    t_utc: str
    frame: str
    axis_labels: tuple[str, str]
    layers: list[dict[str, Any]] = field(default_factory=list)
    vectors: list[list[float | str]] = field(default_factory=list)
    vector_count: int = 0
    points: list[dict[str, Any]] = field(default_factory=list)
    figures: dict[str, Any] = field(default_factory=dict)
    bounds: list[list[float]] | None = None

    def legends(self) -> list[tuple[str, Legend]]:
        """(layer, legend) of every coloured layer."""
        out = []
        for layer in self.layers:
            lg = layer.get("legend_obj")
            if lg is not None:
                out.append((str(layer["name"]), lg))
        return out

    def as_json(self) -> dict[str, Any]:
        """The document the map script reads."""
        layers = [{k: v for k, v in layer.items() if k != "legend_obj"} for layer in self.layers]
        return {"epoch_id": self.epoch_id, "t_utc": self.t_utc, "frame": self.frame,
                "axis_labels": list(self.axis_labels), "layers": layers, "vectors": self.vectors,
                "vector_count": self.vector_count, "points": self.points, "bounds": self.bounds,
                "level_colours": LEVEL_COLOURS, "figures": self.figures}


class OverlayCache:
    """Overlays by (product SHA-256, layer) and map documents, least recently used dropped beyond a size;
    each made once however many requests (and the warmer) ask for it at the same time."""

    def __init__(self, size: int = 48) -> None:
        self.size = size
        self._items: OrderedDict[tuple[str, str], Overlay] = OrderedDict()
        self._docs: OrderedDict[Any, MapDoc] = OrderedDict()
        self._making: dict[Any, threading.Lock] = {}
        self._lock = threading.Lock()

    def _once(self, store: OrderedDict[Any, Any], limit: int, key: Any, make: Any) -> Any:
        """The value under key, made by one caller at a time (others wait for it) when missing."""
        with self._lock:
            hit = store.get(key)
            if hit is not None:
                store.move_to_end(key)
                return hit
            making = self._making.setdefault((id(store), key), threading.Lock())
        with making:
            with self._lock:
                hit = store.get(key)
            if hit is not None:
                return hit
            value = make()
            with self._lock:
                store[key] = value
                while len(store) > limit:
                    store.popitem(last=False)
                self._making.pop((id(store), key), None)
            return value

    def doc(self, key: Any, make: Any) -> MapDoc:
        """A map document by (epoch, products, values), made when missing (the newest 16 are kept)."""
        value: MapDoc = self._once(self._docs, 16, key, make)
        return value

    def get(self, key: tuple[str, str], make: Any) -> Overlay:
        """The overlay of (product SHA-256, layer), made when missing."""
        value: Overlay = self._once(self._items, self.size, key, make)
        return value


def _bounds(transform: Any, shape: tuple[int, int]) -> tuple[tuple[float, float], tuple[float, float]]:
    rows, cols = shape
    x0, x1 = transform.c, transform.c + transform.a * cols
    y0, y1 = transform.f, transform.f + transform.e * rows
    return (min(y0, y1), min(x0, x1)), (max(y0, y1), max(x0, x1))


def _north_up(image: NDArray[Any], transform: Any) -> NDArray[Any]:
    """Rows from high y to low y and columns from low x to high x, as an image overlay is drawn."""
    if transform.e > 0:
        image = image[::-1]
    if transform.a < 0:
        image = image[:, ::-1]
    return image


def _png(rgba: NDArray[np.uint8]) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgba), "RGBA" if rgba.shape[-1] == 4 else "RGB").save(buf, "PNG",
                                                                                                 optimize=False)
    return buf.getvalue()


@dataclass(frozen=True)
class _Small:
    """Bands of a GeoTIFF read at overlay size (NaN for nodata), with the full grid's transform and shape."""

    array: NDArray[np.float64]
    transform: Any
    full_shape: tuple[int, int]


def read_small(path: Path, bands: list[int], max_px: int = OVERLAY_MAX_PX) -> _Small:
    """Read bands straight at overlay size (GDAL's nodata-aware average), never the full-resolution grid."""
    import rasterio
    from rasterio.enums import Resampling
    from rasterio.errors import RasterioIOError

    from server.products.geotiff import FORMAT_VERSION, TAG_VERSION
    from shared.versions import check_version

    try:
        with rasterio.open(path) as src:
            version = src.tags().get(TAG_VERSION)
            if version is not None:
                check_version(int(version) if version.isdigit() else version, str(path), FORMAT_VERSION,
                              field=TAG_VERSION)
            rows, cols = src.height, src.width
            scale = max(1.0, max(rows, cols) / max_px)
            shape = (max(1, round(rows / scale)), max(1, round(cols / scale)))
            bands = [b for b in bands if b <= src.count] or [src.count]
            raw = src.read(bands, out_shape=(len(bands), *shape), masked=True,
                           resampling=Resampling.average if scale > 1.0 else Resampling.nearest)
            data = np.ma.filled(raw.astype(np.float64), np.nan)
            data[~np.isfinite(data)] = np.nan
            return _Small(np.asarray(data, np.float64), src.transform, (rows, cols))
    except RasterioIOError as exc:
        raise SlopewatchError(f"{path}: cannot be read as a GeoTIFF ({exc})") from exc


def make_overlay(path: Path, layer: str) -> Overlay:
    """The PNG overlay of a product file for one layer."""
    bands = {"background": [1, 2, 3], "displacement": [4], "precision": [4]}.get(layer, [1])
    raster = read_small(path, bands)
    arr = raster.array
    full = raster.full_shape
    bounds = _bounds(raster.transform, full)
    legend: Legend | None = None
    if layer == "background":
        rgb = np.stack([arr[i] for i in range(min(3, arr.shape[0]))], axis=-1)
        empty = ~np.isfinite(rgb).all(axis=-1) | (np.nan_to_num(rgb).sum(axis=-1) == 0)
        rgba = np.zeros((*rgb.shape[:2], 4), np.uint8)
        rgba[..., :3] = np.clip(np.nan_to_num(rgb), 0, 255).astype(np.uint8)
        rgba[..., 3] = np.where(empty, 0, 255)
    elif layer == "mask":
        import cv2

        m = (np.nan_to_num(arr[0]) >= 0.5).astype(np.uint8)
        edge = cv2.morphologyEx(m, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        rgba = np.zeros((*m.shape, 4), np.uint8)
        rgba[edge] = (0, 0, 0, 255)
    else:
        title, cmap = LAYERS[layer]
        small = arr[0]
        vmin, vmax = robust_range(small, symmetric=layer == "difference")
        rgba = colourise(small, cmap, vmin, vmax)
        legend = Legend(title, cmap, vmin, vmax, "m")
    rgba = _north_up(rgba, raster.transform)
    return Overlay(_png(rgba), bounds, legend, full, (int(rgba.shape[0]), int(rgba.shape[1])))


def _products(session: Session, epoch_id: int) -> dict[str, Product]:
    return {p.name: p for p in session.scalars(select(Product).where(Product.epoch_id == epoch_id)).all()}


def _read_json(ctx: ServerContext, p: Product | None) -> dict[str, Any]:
    if p is None:
        return {}
    path = ctx.paths.resolve(p.path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SlopewatchError(f"{path}: cannot be read as JSON ({exc})") from None
    return doc if isinstance(doc, dict) else {}


def layer_product(prods: dict[str, Product], layer: str, frame: str) -> Product | None:
    """The product that a layer is drawn from, in the frame of the change products."""
    names = {"background": f"surface/ortho_{frame}.tif", "difference": DIFFERENCE, "displacement": DISPLACEMENT,
             "mask": MASK, "precision": f"surface/surface_{frame}.tif"}
    return prods.get(names[layer])


def change_report(ctx: ServerContext, prods: dict[str, Product]) -> dict[str, Any]:
    """The change stage's report.json: a product, or the file beside the difference raster."""
    if REPORT in prods:
        return _read_json(ctx, prods[REPORT])
    diff = prods.get(DIFFERENCE)
    if diff is None:
        return {}
    path = ctx.paths.resolve(diff.path).parent / "report.json"
    if not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SlopewatchError(f"{path}: cannot be read as JSON ({exc})") from None
    return doc if isinstance(doc, dict) else {}


def frame_of(ctx: ServerContext, prods: dict[str, Product]) -> str:
    """'slope' or 'map': the grid the change stage compared (from its report)."""
    frame = str(change_report(ctx, prods).get("frame", "slope"))
    return frame if frame in ("slope", "map") else "slope"


def _to_frame(ctx: ServerContext, prods: dict[str, Product], frame: str,
              xyz: NDArray[np.float64]) -> NDArray[np.float64]:
    """World points (N, 3) in the map's frame (N, 2)."""
    if frame == "map" or len(xyz) == 0:
        return xyz[:, :2]
    from shared.geometry.slope_frame import SlopeFrame

    fr = _read_json(ctx, prods.get(SURFACE_JSON)).get("slope_frame")
    if not fr:
        raise SlopewatchError(f"epoch products lack {SURFACE_JSON}: cannot place world vectors in the slope frame")
    sf = SlopeFrame(np.array(fr["origin_m"], float), np.array(fr["axes"], float))
    out: NDArray[np.float64] = sf.to_slope(xyz)[:, :2]
    return out


def level_of(value: float | None, thresholds: dict[str, float]) -> str:
    """The highest alert level a value reaches (or 'none')."""
    reached = "none"
    if value is None or not np.isfinite(value):
        return reached
    for lv in LEVELS:
        t = thresholds.get(lv)
        if t is not None and abs(value) >= t:
            reached = lv
    return reached


def displacement_thresholds(ctx: ServerContext, point_id: str | None = None,
                            zone: str | None = None) -> dict[str, float]:
    """The lowest displacement thresholds (m) of the rules that cover a point (any rule when none given)."""
    out: dict[str, float] = {}
    for rule in ctx.config.alerts.rules:
        if rule.quantity != "displacement":
            continue
        if point_id is not None and not (rule.point == point_id or (zone is not None and rule.zone == zone)):
            continue
        for lv in LEVELS:
            t = getattr(rule, lv)
            if t is not None:
                out[lv] = min(out.get(lv, t), t)
    return out


def map_doc(ctx: ServerContext, session: Session, epoch: Epoch, cache: OverlayCache) -> MapDoc:
    """The map of an epoch, from the cache while its products and series are unchanged."""
    prods = _products(session, epoch.id)
    values = session.scalars(select(SeriesValue).where(SeriesValue.epoch_id == epoch.id)).all()
    key = (epoch.id, tuple(sorted((p.name, p.sha256) for p in prods.values())),
           tuple(sorted((v.point_id, v.displacement_m, v.velocity_m_per_day) for v in values)))
    return cache.doc(key, lambda: _map_doc(ctx, epoch, prods, {v.point_id: v for v in values}, cache))


def _map_doc(ctx: ServerContext, epoch: Epoch, prods: dict[str, Product], values: dict[str, SeriesValue],
             cache: OverlayCache) -> MapDoc:
    """The map of an epoch: layers (made or taken from the cache), arrows, virtual points, figures."""
    frame = frame_of(ctx, prods)
    labels = ("u along strike (m)", "v down the dip (m)") if frame == "slope" else ("Easting (m)", "Northing (m)")
    doc = MapDoc(epoch.id, epoch.t_utc.strftime("%Y-%m-%d %H:%M:%S UTC"), frame, labels)
    todo = [(layer, title, p) for layer, (title, _) in LAYERS.items()
            if (p := layer_product(prods, layer, frame)) is not None and ctx.paths.resolve(p.path).is_file()]
    with ThreadPoolExecutor(max_workers=max(1, min(len(todo), os.cpu_count() or 1))) as pool:  # GDAL frees the GIL
        made = list(pool.map(lambda item: overlay(ctx, item[2], item[0], cache), todo))
    for (layer, title, _), ov in zip(todo, made, strict=True):
        doc.layers.append({"name": layer, "title": title, "url": f"/web/overlays/{epoch.id}/{layer}.png",
                           "bounds": [list(ov.bounds[0]), list(ov.bounds[1])], "full_px": list(ov.full_shape),
                           "served_px": list(ov.shape), "legend_obj": ov.legend,
                           "legend": None if ov.legend is None else {"vmin": ov.legend.vmin, "vmax": ov.legend.vmax,
                                                                     "unit": ov.legend.unit,
                                                                     "colormap": ov.legend.colormap}})
        if doc.bounds is None or layer in ("difference", "displacement"):
            doc.bounds = [list(ov.bounds[0]), list(ov.bounds[1])]
    thresholds = displacement_thresholds(ctx)
    vec = prods.get(VECTORS)
    if vec is not None and ctx.paths.resolve(vec.path).is_file():
        feats = _read_json(ctx, vec).get("features", [])
        starts, ends = [], []
        for f in feats:
            (a, b) = f["geometry"]["coordinates"][:2]
            if None in a or None in b:
                continue
            starts.append(a)
            ends.append(b)
        doc.vector_count = len(starts)
        if starts:
            s = _to_frame(ctx, prods, frame, np.array(starts, float))
            e = _to_frame(ctx, prods, frame, np.array(ends, float))
            mag = np.linalg.norm(np.array(ends, float) - np.array(starts, float), axis=1)
            step = max(1, len(s) // VECTOR_MAX)
            for i in range(0, len(s), step):
                doc.vectors.append([round(float(s[i, 0]), 3), round(float(s[i, 1]), 3), round(float(e[i, 0]), 4),
                                    round(float(e[i, 1]), 4), round(float(mag[i]), 4),
                                    level_of(float(mag[i]), thresholds)])
    vps = ctx.site.virtual_points
    if vps:
        xy = _to_frame(ctx, prods, frame, np.array([[q.x_m, q.y_m, q.z_m] for q in vps], float)) \
            if (frame == "map" or SURFACE_JSON in prods) else None
        for i, vp in enumerate(vps):
            v = values.get(vp.id)
            disp = None if v is None else v.displacement_m
            doc.points.append({"id": vp.id, "zone": vp.zone,
                               "x": None if xy is None else round(float(xy[i, 0]), 3),
                               "y": None if xy is None else round(float(xy[i, 1]), 3),
                               "displacement_m": disp,
                               "velocity_m_per_day": None if v is None else v.velocity_m_per_day,
                               "level": level_of(disp, displacement_thresholds(ctx, vp.id, vp.zone))})
    report = change_report(ctx, prods)
    stable = report.get("stable_after") or {}
    coreg = report.get("coregistration") or {}
    doc.figures = {"stable_rms_m": stable.get("rms"), "stable_nmad_m": stable.get("nmad"),
                   "stable_median_m": stable.get("median"), "stable_cells": stable.get("count"),
                   "coreg_shift_m": coreg.get("shift_m"), "coreg_method": coreg.get("method"),
                   "changed_area_m2": (report.get("change_mask") or {}).get("changed_area_m2")}
    return doc


def overlay(ctx: ServerContext, p: Product, layer: str, cache: OverlayCache) -> Overlay:
    """The overlay of a product for a layer, from the cache or made now."""
    return cache.get((p.sha256, layer), lambda: make_overlay(ctx.paths.resolve(p.path), layer))
