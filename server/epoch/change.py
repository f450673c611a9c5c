"""compare_with_reference: an epoch's surface against the reference's, on the site's stable ground (DESIGN 7-9).

Reads two surface folders as build_surface writes them, co-registers on the stable ground and writes into
out (staged beside it, renamed when complete); the files are listed in server/epoch/change_products.py.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np

from server.epoch.change_products import (
    frame_tags,
    point_displacements,
    write_difference_products,
    write_products,
    write_series,
)
from server.epoch.folder import EpochPictures
from server.epoch.refusals import EpochRefused
from server.epoch.results import ChangeResult, products_in
from server.epoch.surface_folder import (
    check_out,
    discard,
    jsonable,
    publish,
    read_surface_meta,
    staging_dir,
)
from server.pipeline.area_correlation import AreaCorrelationParams
from server.pipeline.change import ChangeParams, change_report, measure_change, track_points
from server.pipeline.change_mask import ChangeMaskParams
from server.pipeline.correspond import EpochGrid, MatchParams
from server.pipeline.icp import VoxelIcpParams
from server.pipeline.map_view import cell_centres
from server.pipeline.reference_features import ReferenceFeatures, array_sha256
from server.pipeline.resample import geometry_of, resample_onto
from server.pipeline.site_masks import polygon_masks
from server.products.geotiff import read_geotiff
from shared.config.site import SiteConfig
from shared.errors import FormatError, SlopewatchError
from shared.fsutil import atomic_write_text
from shared.geometry.camera import camera_from_site
from shared.geometry.slope_frame import SlopeFrame

REPORT_FORMAT = "slopewatch-change"
REFERENCE_CACHE_DIR = "change_reference"  # beside a reference's products: what later epochs' comparisons reuse
SITE_MASKS_FILE = "site_masks.npz"  # in compare_with_reference's cache_dir: the polygons' cells on the reference
REPORT_VERSION = 1
TRACK_KEYS = ("left", "right")


@dataclass(frozen=True)
class ChangeOptions:
    """How the comparison is made (the `pipeline change` options)."""

    frame: Literal["slope", "map"] = "slope"
    stable_mask: Path | None = None
    threshold_m: float = 0.05
    k_sigma: float = 2.0
    min_cell_fraction: float = 0.25
    min_area_m2: float = 4.0
    coregister: bool = True
    area_matcher: bool = True
    area_source: Literal["ortho", "shaded"] = "ortho"
    max_displacement_m: float = 0.8
    area_max_displacement_m: float = 2.0
    point_radius_m: float = 6.0
    track_in_pictures: bool = True

    def check(self) -> None:
        """Refuse values out of range, naming the option."""
        for name, val in (("--threshold-m", self.threshold_m), ("--k-sigma", self.k_sigma),
                          ("--max-displacement-m", self.max_displacement_m),
                          ("--area-max-displacement-m", self.area_max_displacement_m),
                          ("--point-radius-m", self.point_radius_m)):
            if not val > 0:
                raise SlopewatchError(f"{name} {val}: must be > 0")
        if self.min_area_m2 < 0:
            raise SlopewatchError(f"--min-area-m2 {self.min_area_m2}: must be >= 0")
        if not 0 <= self.min_cell_fraction < 1:
            raise SlopewatchError(f"--min-cell-fraction {self.min_cell_fraction}: expected 0 <= f < 1")

    def params(self) -> ChangeParams:
        """The pipeline's ChangeParams for these options."""
        area_search = max(self.area_max_displacement_m, self.max_displacement_m)
        return ChangeParams(
            coregister=self.coregister,
            mask=ChangeMaskParams(threshold_m=self.threshold_m, k_sigma=self.k_sigma, min_area_m2=self.min_area_m2),
            match=MatchParams(max_displacement_m=self.max_displacement_m),
            area=AreaCorrelationParams(max_displacement_m=area_search, source=self.area_source)
            if self.area_matcher else None,
            voxel_icp=VoxelIcpParams(max_distance_m=max(1.0, self.max_displacement_m)),
            point_radius_m=self.point_radius_m,
        )


@dataclass(frozen=True)
class SurfaceSide:
    """One side of the comparison: its surface folder and, when at hand, its pictures and their cameras."""

    surface_dir: Path
    pictures: EpochPictures | None = None
    site: SiteConfig | None = None


def drop_weak_cells(surface: Any, min_cell_fraction: float) -> int:
    """Blank the heights of cells holding fewer points than min_cell_fraction x the median count; how many.

    Such cells lie at the edges of matching holes (occlusions, rejected pixels), where the surface stage's
    gross errors gather: on the full-resolution twin, 84 % of the points off by > 1 m lie within 2 px of a
    hole, and leaving out cells under a quarter of the usual count took the stable difference from 3.5 to
    2.8 cm RMS while keeping 89 % of the cells.
    """
    if surface.array.shape[0] < 2 or min_cell_fraction <= 0:
        return 0
    height, count = surface.array[0], surface.array[1]
    filled = np.isfinite(height) & (count > 0)
    if not filled.any():
        return 0
    weak = filled & (count < min_cell_fraction * float(np.median(count[filled])))
    height[weak] = np.nan
    return int(weak.sum())


def read_surface_folder(folder: Path, frame: str, min_cell_fraction: float = 0.0) -> tuple[dict[str, Any], Any, Any]:
    """surface.json, height raster (weak cells blanked) and grey ortho of one surface folder."""
    meta = read_surface_meta(folder)
    surface = read_geotiff(folder / f"surface_{frame}.tif", band=None)
    ortho = read_geotiff(folder / f"ortho_{frame}.tif", band=None)
    if surface.array.ndim != 3 or ortho.array.shape[-2:] != surface.array.shape[-2:]:
        raise FormatError(str(folder), f"surface_{frame}.tif", "height bands and ortho differ in grid")
    drop_weak_cells(surface, min_cell_fraction)
    grey = np.nanmean(ortho.array, axis=0) if ortho.array.ndim == 3 else ortho.array
    grey = np.where(np.isfinite(surface.array[0]), grey, np.nan)
    return meta, surface, grey


def _stable_and_area(site: SiteConfig, options: ChangeOptions, ref_s: Any, world: Callable[[], Any],
                     shape: tuple[int, int], cache: ReferenceFeatures | None = None) -> tuple[Any, Any]:
    """Stable cells (the --stable mask, else the site's stable polygons seen by the cameras) and the AOI.

    The polygons' cells depend only on the reference grid and the site: with a cache (the reference folder's,
    keyed by the grid's heights, frame and transform, the cameras and the polygons) every later epoch reads
    them instead of projecting every cell into every camera again.
    """
    if options.stable_mask is not None:
        m = read_geotiff(options.stable_mask)
        flags = np.where(np.isfinite(m.array), (m.array != 0).astype(float), np.nan)
        on = resample_onto(flags, m.transform, m.crs, ref_s.transform, ref_s.shape, ref_s.crs, method="nearest")
        return np.isfinite(on) & (on > 0.5), None
    cams = {k: camera_from_site(s) for k, s in site.cameras.items() if s.orientation is not None}
    if not cams or not site.stable_areas:
        raise EpochRefused(f"site {site.site_id!r} has no oriented cameras or no stable_areas: nothing to "
                           "co-register on (pass a stable mask GeoTIFF)", "no_stable_area")
    st_polys: dict[str, list[list[tuple[float, float]]]] = {}
    aoi_polys: dict[str, list[list[tuple[float, float]]]] = {}
    for poly in site.stable_areas:
        st_polys.setdefault(poly.camera, []).append([(float(u), float(v)) for u, v in poly.vertices_px])
    for poly in site.areas_of_interest:
        aoi_polys.setdefault(poly.camera, []).append([(float(u), float(v)) for u, v in poly.vertices_px])

    def compute() -> dict[str, Any]:
        st_flat, aoi_flat = polygon_masks(world(), cams, st_polys, aoi_polys)
        return {"stable": st_flat.reshape(shape), "area": aoi_flat.reshape(shape)}

    key = {"frame": options.frame, "transform": [float(v) for v in tuple(ref_s.transform)[:6]],
           "shape": list(shape), "crs": str(ref_s.crs),
           "cameras": {k: site.cameras[k].model_dump(mode="json") for k in sorted(cams)},
           "stable_polygons": st_polys, "aoi_polygons": aoi_polys}
    got = compute() if cache is None else cache.get("site_masks", key, compute)
    stable, area = np.asarray(got["stable"], bool), np.asarray(got["area"], bool)
    if stable.shape != shape or area.shape != shape:
        raise FormatError(str(cache.path if cache is not None else "site masks"), "site_masks",
                          f"grids of {stable.shape}, not {shape}")
    return stable.copy(), (area.copy() if aoi_polys else None)


def _tracks(site: SiteConfig, reference: SurfaceSide, epoch: SurfaceSide, points: list[list[float]],
            normal: Any, enabled: bool) -> tuple[list[Any] | None, dict[str, Any]]:
    """Virtual points tracked in the stereo pictures (server.pipeline.change.track_points), or why not."""
    import cv2

    info: dict[str, Any] = {"method": "grid_area_ncc"}
    if not points:
        return None, info
    if not enabled:
        info["note"] = "tracking in the pictures switched off"
        return None, info
    if reference.pictures is None or epoch.pictures is None:
        info["note"] = "pictures not found (none given, none named by the surfaces); measured on the grids"
        return None, info
    cams, images = [], []
    for side in (reference, epoch):
        side_site = side.site or site
        assert side.pictures is not None
        if not all(k in side_site.cameras and side_site.cameras[k].orientation is not None for k in TRACK_KEYS) \
                or not all(k in side.pictures.files for k in TRACK_KEYS):
            info["note"] = "no oriented 'left' and 'right' cameras with pictures; measured on the grids"
            return None, info
        cams.append({k: camera_from_site(side_site.cameras[k]) for k in TRACK_KEYS})
        imgs = {}
        for k in TRACK_KEYS:
            pic = side.pictures.files[k]
            img = cv2.imread(str(pic), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise EpochRefused(f"{pic}: not a picture OpenCV can read", "undecodable")
            model = side_site.cameras[k]
            if img.shape != (model.height_px, model.width_px):
                raise EpochRefused(f"{pic}: {img.shape[1]} x {img.shape[0]} px, but camera {k!r} is "
                                   f"{model.width_px} x {model.height_px} px", "input")
            imgs[k] = img.astype(np.float32)
        images.append(imgs)
    tracks = track_points(images[0], images[1], cams[0], cams[1], np.asarray(points, dtype=np.float64),
                          normal=normal)  # template grids on the slope plane when the surfaces have one
    assert reference.pictures is not None and epoch.pictures is not None
    info = {"method": "picture_tracking",
            "reference_pictures": [str(reference.pictures.files[k]) for k in TRACK_KEYS],
            "epoch_pictures": [str(epoch.pictures.files[k]) for k in TRACK_KEYS]}
    return tracks, info


def compare_with_reference(site: SiteConfig, reference: SurfaceSide, epoch: SurfaceSide, out: Path,
                           options: ChangeOptions | None = None, *, epoch_time_utc: str | None = None,
                           time_source: str = "given", previous_rows: list[dict[str, Any]] | None = None,
                           replace_out: bool = False, cache_dir: Path | None = None) -> ChangeResult:
    """Difference along the slope normal, change mask, 3D vectors and virtual-point displacements.

    Co-registration on stable ground (Nuth & Kaab), the change mask at 5 cm or k sigma, seed 000's Harris +
    relaxation vectors (eqs. 7-18) with seed 001's comparison matchers, 2 x 2 m medians, and each virtual
    point tracked in the pictures when both sides have them. Refuses a non-empty out before computing
    unless replace_out. cache_dir: where what depends on the reference alone is kept for the next epochs
    (the reference folder's; None: computed every time).
    """
    o = options or ChangeOptions()
    o.check()
    t0 = time.perf_counter()
    if not replace_out:
        check_out(out)
    timings: dict[str, float] = {}
    ref_meta, ref_s, ref_grey = read_surface_folder(reference.surface_dir, o.frame, o.min_cell_fraction)
    ep_meta, ep_s, ep_grey = read_surface_folder(epoch.surface_dir, o.frame, o.min_cell_fraction)
    for label, meta in (("reference", ref_meta), ("epoch", ep_meta)):
        if meta.get("site_id") != site.site_id:
            raise SlopewatchError(f"{label} surface of site {meta.get('site_id')!r}, not {site.site_id!r}")
    frame = None
    if "slope_frame" in ref_meta:
        frame = SlopeFrame(np.array(ref_meta["slope_frame"]["origin_m"], float),
                           np.array(ref_meta["slope_frame"]["axes"], float))
    if o.frame == "slope":
        if ref_meta.get("slope_frame") != ep_meta.get("slope_frame"):
            raise SlopewatchError("reference and epoch were gridded in different slope frames; regrid the epoch "
                                  "on the reference (build the surface with the reference)")
        if frame is None:
            raise FormatError(str(reference.surface_dir / "surface.json"), "slope_frame", "missing")
    ep_height = resample_onto(ep_s.array[0], ep_s.transform, ep_s.crs, ref_s.transform, ref_s.shape, ref_s.crs)
    ep_ortho = resample_onto(ep_grey, ep_s.transform, ep_s.crs, ref_s.transform, ref_s.shape, ref_s.crs)
    geometry = geometry_of(ref_s.transform, ref_s.shape, ref_s.crs)
    if geometry.geographic:
        raise SlopewatchError("surface grids must be metric (slope frame or projected CRS), not degrees")
    ref_grid = EpochGrid(height=ref_s.array[0], ortho=ref_grey, geometry=geometry)
    ep_grid = EpochGrid(height=ep_height, ortho=ep_ortho, geometry=geometry)
    if not np.isfinite(ref_grid.height).any() or not np.isfinite(ep_grid.height).any():
        raise EpochRefused("a surface model has no valid cells (all nodata)", "no_overlap")
    if not (np.isfinite(ref_grid.height) & np.isfinite(ep_grid.height)).any():
        raise EpochRefused("the reference and epoch surface models do not overlap", "no_overlap")

    timings["read_s"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    rows, cols = ref_grid.height.shape
    heights = np.nan_to_num(ref_grid.height)

    def world() -> Any:
        gx, gy = cell_centres(tuple(geometry.transform), (rows, cols))  # type: ignore[arg-type]
        plane = np.stack([gx.ravel(), gy.ravel(), heights.ravel()], axis=1)
        return frame.to_world(plane) if o.frame == "slope" and frame is not None else plane

    if cache_dir is None:
        stable, area = _stable_and_area(site, o, ref_s, world, (rows, cols))
    else:  # the reference grid's own hash keys the cache (its frame, too, through the world points)
        surface_key = array_sha256(heights) + json.dumps(ref_meta.get("slope_frame"), sort_keys=True)
        with ReferenceFeatures(cache_dir / SITE_MASKS_FILE, surface_key) as cache:
            stable, area = _stable_and_area(site, o, ref_s, world, (rows, cols), cache)
    stable &= np.isfinite(ref_grid.height) & np.isfinite(ep_grid.height)
    if not stable.any():
        raise EpochRefused("no stable area left inside the overlap of the two surface models", "no_stable_area")
    params = o.params()
    points_xy = None
    if site.virtual_points:
        vp = np.array([[v.x_m, v.y_m, v.z_m] for v in site.virtual_points])
        points_xy = (frame.to_slope(vp) if o.frame == "slope" and frame is not None else vp)[:, :2]
    timings["masks_s"] = time.perf_counter() - t1
    points = [] if points_xy is None else [[v.x_m, v.y_m, v.z_m] for v in site.virtual_points]

    def tracked() -> tuple[list[Any] | None, dict[str, Any]]:
        start = time.perf_counter()
        out = _tracks(site, reference, epoch, points, None if frame is None else frame.normal, o.track_in_pictures)
        timings["tracks_s"] = time.perf_counter() - start
        return out

    created = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    slope_frame = frame if o.frame == "slope" else None
    date = str(epoch_time_utc or created)
    tags = frame_tags(site, slope_frame, o.frame)
    stage = staging_dir(out, replace=replace_out)
    try:
        def difference_products(difference: Any, mask: Any) -> None:
            start = time.perf_counter()
            write_difference_products(stage, difference, mask, site, slope_frame, ref_s, date, tags)
            timings["write_early_s"] = time.perf_counter() - start

        # the virtual points tracked in the pictures need none of the grids' results: decoded and matched in a
        # thread beside the comparison (JPEG decoding and OpenCV's matching release the GIL); the products of the
        # difference and the change mask are written while the matchers run
        with ThreadPoolExecutor(max_workers=1) as pool:
            tracks_job = pool.submit(tracked)
            t1 = time.perf_counter()
            result = measure_change(ref_grid, ep_grid, stable, area, params, points_xy,
                                    after_mask=difference_products)
            timings["measure_s"] = time.perf_counter() - t1
            timings.update(result.timings_s)
            tracks, track_info = tracks_job.result()
        report: dict[str, Any] = {
            "format": REPORT_FORMAT, "format_version": REPORT_VERSION, "site_id": site.site_id,
            "epoch_time_utc": epoch_time_utc, "epoch_time_source": time_source,
            "frame": o.frame, "reference": str(reference.surface_dir), "epoch": str(epoch.surface_dir),
            "created_utc": created,
            "grid": {"shape": [rows, cols], "cell_m": list(geometry.pixel_size_m()),
                     "stable_cells": int(stable.sum())},
            "virtual_point_radius_m": params.point_radius_m if params.area is not None else 2.0,
            "virtual_points_source": track_info,
            **change_report(result)}
        rows_out = point_displacements(result, site, slope_frame, tracks, date,
                                       float(report["virtual_point_radius_m"]))
        t1 = time.perf_counter()
        write_products(stage, result, site, slope_frame, ref_s, date, tags, rows_out,
                       float(report["virtual_point_radius_m"]), difference_written=True)
        report["virtual_points"] = [p.row() for p in rows_out]
        if previous_rows is not None:
            report["series"] = write_series(stage, previous_rows + report["virtual_points"], site.site_id)
        timings["write_s"] = time.perf_counter() - t1  # the report itself aside
        timings["total_s"] = time.perf_counter() - t0
        report["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
        atomic_write_text(stage / "report.json", json.dumps(jsonable(report), indent=2, allow_nan=False) + "\n")
        publish(stage, out)
    except BaseException:
        discard(stage)
        raise
    doc = jsonable(report)
    qc = {k: doc[k] for k in ("stable_before", "stable_after", "change_mask") if k in doc}
    products = [p for p in products_in(out, out.name) if p.name != f"{out.name}/report.json"]
    # the API's "latest displacement" links take the first product of each kind: displacement first
    products.sort(key=lambda p: (not p.name.startswith(f"{out.name}/displacement"), p.name))
    return ChangeResult(folder=out, qc=qc, report=doc, points=rows_out, products=products,
                        timings_s=doc["timings_s"])
