"""`slopewatch pipeline change`: compare an epoch's surface model with the reference and write the products.

Reads two surface folders as `slopewatch pipeline surface` writes them (surface.json, surface_slope.tif /
ortho_slope.tif, or the map-view pair with --frame map), co-registers on the site's stable ground, and writes
into --out (staged beside it, renamed when complete):
  difference.tif / difference.png       difference along the slope normal after co-registration (m)
  change_mask.tif                        1 = changed (5 cm or k sigma, per cell, smoothed or in a quarter of
                                         the cells within 2 m; minimum area)
  displacement.tif / displacement.png    2 x 2 m grid medians: bands dx, dy, dz, magnitude (grid frame)
  vectors_relaxation.{geojson,csv}       seed 000 matcher, world coordinates (site CRS)
  vectors_area.{geojson,csv}             seed 001 area-correlation matcher (comparison)
  vectors_icp_voxels.{geojson,csv}       seed 001 ICP-Matching in 10 m voxels (comparison)
  virtual_points.{csv,json}              displacement at the site's virtual points (this epoch's series rows):
                                         tracked in the stereo pictures when they are at hand (NCC + ray
                                         intersection), else dense area correlation of the grids within 6 m
  virtual_points_series.{csv,json,png}   with --previous: all epochs, robust weekly moving average (seed 002),
                                         velocity and acceleration with uncertainty (server.pipeline.series
                                         kinematics_at, 30-day window)
  report.json                            format version, co-registration, statistics, matcher comparison
"""

from __future__ import annotations

import argparse
import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from server.epoch.surface_folder import SURFACE_FORMAT_VERSION
from shared.errors import FormatError, SlopewatchError
from shared.fsutil import atomic_write_text
from shared.versions import document_version

NAME = "change"
HELP = "compare an epoch's surface model with the reference: difference, change mask, vectors, grids, series"
REPORT_FORMAT = "slopewatch-change"
REPORT_VERSION = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Command-line arguments."""
    parser.add_argument("--site", type=Path, required=True, help="site.toml (stable areas, virtual points)")
    parser.add_argument("--reference", type=Path, required=True, help="reference epoch surface folder")
    parser.add_argument("--epoch", type=Path, required=True, help="epoch surface folder to compare")
    parser.add_argument("--out", type=Path, required=True, help="products folder (must not exist or be empty)")
    parser.add_argument("--frame", choices=("slope", "map"), default="slope", help="grid to compare (default slope)")
    parser.add_argument("--stable", type=Path, default=None,
                        help="stable mask GeoTIFF on the grid (non-zero = stable) instead of the site polygons")
    parser.add_argument("--threshold-m", type=float, default=0.05, help="change threshold (default 0.05 m)")
    parser.add_argument("--k-sigma", type=float, default=2.0, help="threshold in stable-ground sigmas (default 2)")
    parser.add_argument("--min-cell-fraction", type=float, default=0.25,
                        help="leave out cells holding fewer points than this fraction of the median count "
                             "(hole edges, where gross errors gather; default 0.25, 0 keeps all)")
    parser.add_argument("--min-area-m2", type=float, default=4.0,
                        help="smallest changed region kept (default 4 m^2: one 2 x 2 m output cell)")
    parser.add_argument("--no-coregister", action="store_true", help="skip the stable-ground co-registration")
    parser.add_argument("--no-area-matcher", action="store_true", help="skip the seed 001 comparison matcher")
    parser.add_argument("--area-source", choices=("ortho", "shaded"), default="ortho",
                        help="what the seed 001 matcher correlates: orthoimages or shaded relief (default ortho)")
    parser.add_argument("--max-displacement-m", type=float, default=0.8,
                        help="largest move since the reference that the matchers search for (default 0.8 m)")
    parser.add_argument("--area-max-displacement-m", type=float, default=2.0,
                        help="search radius of the area matcher and the virtual points (default 2 m, or "
                             "--max-displacement-m when larger): NCC search is cheap and slides outrun 0.8 m")
    parser.add_argument("--point-radius-m", type=float, default=6.0,
                        help="virtual points: median of the chips within this distance (default 6 m)")
    parser.add_argument("--pictures", choices=("auto", "off"), default="auto",
                        help="virtual points tracked in the stereo pictures (auto: the pictures each surface folder's "
                             "report.json names; off: from the surface grids only)")
    parser.add_argument("--reference-pictures", type=Path, nargs=2, metavar=("LEFT", "RIGHT"), default=None,
                        help="the reference epoch's left and right pictures (instead of its report.json inputs)")
    parser.add_argument("--epoch-pictures", type=Path, nargs=2, metavar=("LEFT", "RIGHT"), default=None,
                        help="the epoch's left and right pictures (instead of its report.json inputs)")
    parser.add_argument("--epoch-site", type=Path, default=None,
                        help="site.toml whose cameras describe the epoch pictures (default: a site.toml beside "
                             "them, as the stabilise stage writes, else --site)")
    parser.add_argument("--previous", type=Path, nargs="*", default=[],
                        help="earlier change folders (same site): their virtual_points.json rows extend the series")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def _drop_weak_cells(surface: Any, min_cell_fraction: float) -> int:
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


def _read_folder(folder: Path, frame: str, min_cell_fraction: float = 0.0) -> tuple[dict[str, Any], Any, Any, Any]:
    """surface.json, height raster (weak cells blanked), precision array, grey ortho of one surface folder."""
    from server.products.geotiff import read_geotiff

    meta_path = folder / "surface.json"
    if not meta_path.is_file():
        raise SlopewatchError(f"{folder}: no surface.json (not a surface folder)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise FormatError(str(meta_path), "json", str(exc)) from None
    if meta.get("format") != "slopewatch-surface":
        raise FormatError(str(meta_path), "format", "expected 'slopewatch-surface'")
    document_version(meta, str(meta_path), SURFACE_FORMAT_VERSION)
    surface = read_geotiff(folder / f"surface_{frame}.tif", band=None)
    ortho = read_geotiff(folder / f"ortho_{frame}.tif", band=None)
    if surface.array.ndim != 3 or ortho.array.shape[-2:] != surface.array.shape[-2:]:
        raise FormatError(str(folder), f"surface_{frame}.tif", "height bands and ortho differ in grid")
    _drop_weak_cells(surface, min_cell_fraction)
    grey = np.nanmean(ortho.array, axis=0) if ortho.array.ndim == 3 else ortho.array
    height = surface.array[0]
    grey = np.where(np.isfinite(height), grey, np.nan)
    precision = surface.array[3] if surface.array.shape[0] >= 4 else None
    return meta, surface, precision, grey


def run(args: argparse.Namespace) -> int:
    """Read, compare, write the products folder, print the report."""
    from server.epoch.surface_folder import discard, jsonable, publish, staging_dir
    from server.pipeline.area_correlation import AreaCorrelationParams
    from server.pipeline.change import ChangeParams, change_report, measure_change
    from server.pipeline.change_mask import ChangeMaskParams
    from server.pipeline.coregister import CoregistrationError
    from server.pipeline.correspond import EpochGrid, MatchParams
    from server.pipeline.icp import VoxelIcpParams
    from server.pipeline.resample import GridMismatchError, geometry_of, resample_onto
    from server.pipeline.site_masks import polygon_masks
    from server.products.geotiff import read_geotiff
    from shared.config import load_config
    from shared.config.site import SiteConfig
    from shared.geometry.camera import camera_from_site
    from shared.geometry.slope_frame import SlopeFrame

    for name, val in (("--threshold-m", args.threshold_m), ("--k-sigma", args.k_sigma),
                      ("--max-displacement-m", args.max_displacement_m),
                      ("--area-max-displacement-m", args.area_max_displacement_m),
                      ("--point-radius-m", args.point_radius_m)):
        if not val > 0:
            raise SlopewatchError(f"{name} {val}: must be > 0")
    if args.min_area_m2 < 0:
        raise SlopewatchError(f"--min-area-m2 {args.min_area_m2}: must be >= 0")
    site = load_config(args.site, SiteConfig)
    previous_rows = _previous_rows(args.previous, site.site_id)
    if not 0 <= args.min_cell_fraction < 1:
        raise SlopewatchError(f"--min-cell-fraction {args.min_cell_fraction}: expected 0 <= f < 1")
    ref_meta, ref_s, _ref_prec, ref_grey = _read_folder(args.reference, args.frame, args.min_cell_fraction)
    ep_meta, ep_s, _ep_prec, ep_grey = _read_folder(args.epoch, args.frame, args.min_cell_fraction)
    for label, meta in (("--reference", ref_meta), ("--epoch", ep_meta)):
        if meta.get("site_id") != site.site_id:
            raise SlopewatchError(f"{label}: surface of site {meta.get('site_id')!r}, not {site.site_id!r}")
    frame = None
    if "slope_frame" in ref_meta:
        frame = SlopeFrame(np.array(ref_meta["slope_frame"]["origin_m"], float),
                           np.array(ref_meta["slope_frame"]["axes"], float))
    if args.frame == "slope":
        if ref_meta.get("slope_frame") != ep_meta.get("slope_frame"):
            raise SlopewatchError("reference and epoch were gridded in different slope frames; regrid the epoch "
                                  "on the reference (slopewatch pipeline surface --reference)")
        if frame is None:
            raise FormatError(str(args.reference / "surface.json"), "slope_frame", "missing")
    try:
        ep_height = resample_onto(ep_s.array[0], ep_s.transform, ep_s.crs, ref_s.transform, ref_s.shape, ref_s.crs)
        ep_ortho = resample_onto(ep_grey, ep_s.transform, ep_s.crs, ref_s.transform, ref_s.shape, ref_s.crs)
    except GridMismatchError as exc:
        raise SlopewatchError(f"cannot bring the epoch onto the reference grid: {exc}") from exc
    geometry = geometry_of(ref_s.transform, ref_s.shape, ref_s.crs)
    if geometry.geographic:
        raise SlopewatchError("surface grids must be metric (slope frame or projected CRS), not degrees")
    reference = EpochGrid(height=ref_s.array[0], ortho=ref_grey, geometry=geometry)
    epoch = EpochGrid(height=ep_height, ortho=ep_ortho, geometry=geometry)
    if not np.isfinite(reference.height).any() or not np.isfinite(epoch.height).any():
        raise SlopewatchError("a surface model has no valid cells (all nodata)")
    if not (np.isfinite(reference.height) & np.isfinite(epoch.height)).any():
        raise SlopewatchError("the reference and epoch surface models do not overlap")

    rows, cols = reference.height.shape
    rr, cc = np.mgrid[0:rows, 0:cols]
    a, b, c, d, e, f = geometry.transform
    gx = a * (cc + 0.5) + b * (rr + 0.5) + c
    gy = d * (cc + 0.5) + e * (rr + 0.5) + f
    gh = np.nan_to_num(reference.height)
    plane = np.stack([gx.ravel(), gy.ravel(), gh.ravel()], axis=1)
    world = frame.to_world(plane) if args.frame == "slope" and frame is not None else plane
    area = None
    if args.stable is not None:
        m = read_geotiff(args.stable)
        flags = np.where(np.isfinite(m.array), (m.array != 0).astype(float), np.nan)
        try:
            on = resample_onto(flags, m.transform, m.crs, ref_s.transform, ref_s.shape, ref_s.crs, method="nearest")
        except GridMismatchError as exc:
            raise SlopewatchError(f"--stable {args.stable}: {exc}") from exc
        stable = np.isfinite(on) & (on > 0.5)
    else:
        cams = {k: camera_from_site(s) for k, s in site.cameras.items() if s.orientation is not None}
        if not cams or not site.stable_areas:
            raise SlopewatchError(f"{args.site}: no oriented cameras or no stable_areas; pass --stable MASK.tif")
        st_polys: dict[str, list[list[tuple[float, float]]]] = {}
        aoi_polys: dict[str, list[list[tuple[float, float]]]] = {}
        for poly in site.stable_areas:
            st_polys.setdefault(poly.camera, []).append([tuple(v) for v in poly.vertices_px])  # type: ignore[misc]
        for poly in site.areas_of_interest:
            aoi_polys.setdefault(poly.camera, []).append([tuple(v) for v in poly.vertices_px])  # type: ignore[misc]
        st_flat, aoi_flat = polygon_masks(world, cams, st_polys, aoi_polys)
        stable = st_flat.reshape(rows, cols)
        area = aoi_flat.reshape(rows, cols) if aoi_polys else None
    stable &= np.isfinite(reference.height) & np.isfinite(epoch.height)
    if not stable.any():
        raise SlopewatchError("no stable area left inside the overlap of the two surface models")

    area_search = max(args.area_max_displacement_m, args.max_displacement_m)
    params = ChangeParams(
        coregister=not args.no_coregister,
        mask=ChangeMaskParams(threshold_m=args.threshold_m, k_sigma=args.k_sigma, min_area_m2=args.min_area_m2),
        match=MatchParams(max_displacement_m=args.max_displacement_m),
        area=None if args.no_area_matcher else AreaCorrelationParams(max_displacement_m=area_search,
                                                                     source=args.area_source),
        voxel_icp=VoxelIcpParams(max_distance_m=max(1.0, args.max_displacement_m)),
        point_radius_m=args.point_radius_m,
    )
    points_xy = None
    if site.virtual_points:
        vp = np.array([[v.x_m, v.y_m, v.z_m] for v in site.virtual_points])
        points_xy = (frame.to_slope(vp) if args.frame == "slope" and frame is not None else vp)[:, :2]
    try:
        result = measure_change(reference, epoch, stable, area, params, points_xy)
    except (CoregistrationError, ValueError) as exc:
        raise SlopewatchError(f"cannot compare {args.epoch} with {args.reference}: {exc}") from exc
    tracks, track_info = _picture_tracks(args, site, [] if points_xy is None else
                                         [[v.x_m, v.y_m, v.z_m] for v in site.virtual_points],
                                         None if frame is None else frame.normal)
    epoch_time, time_source = _epoch_time(args.epoch, ep_meta)
    report = {"format": REPORT_FORMAT, "format_version": REPORT_VERSION, "site_id": site.site_id,
              "epoch_time_utc": epoch_time, "epoch_time_source": time_source,
              "frame": args.frame, "reference": str(args.reference), "epoch": str(args.epoch),
              "created_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
              "grid": {"shape": [rows, cols], "cell_m": list(geometry.pixel_size_m()),
                       "stable_cells": int(stable.sum())},
              "virtual_point_radius_m": params.point_radius_m if params.area is not None else 2.0,
              "virtual_points_source": track_info,
              **change_report(result)}
    stage = staging_dir(args.out)
    try:
        report["virtual_points"] = _write_products(stage, result, site, frame if args.frame == "slope" else None,
                                                   ref_s, ep_meta, report, tracks)
        if args.previous:
            report["series"] = _write_series(stage, previous_rows + report["virtual_points"], site.site_id)
        atomic_write_text(stage / "report.json", json.dumps(jsonable(report), indent=2, allow_nan=False) + "\n")
        publish(stage, args.out)
    except BaseException:
        discard(stage)
        raise
    if args.json:
        from shared.clitools import print_json
        print_json(jsonable(report))
    else:
        m = report["matchers"]["relaxation"]
        print(f"change: stable NMAD {report['stable_after']['nmad']:.3f} m, changed "
              f"{report['change_mask']['changed_area_m2']:.1f} m2, {m['vectors']} vectors "
              f"(median {m['median_magnitude_m']:.3f} m); wrote {args.out}")
    return 0


def _previous_rows(folders: list[Path], site_id: str) -> list[dict[str, Any]]:
    """Series rows of earlier change folders; refuses another site's or a newer format."""
    from server.products.series_files import read_series_json

    rows: list[dict[str, Any]] = []
    for folder in folders:
        path = folder / "virtual_points.json"
        if not path.is_file():
            raise SlopewatchError(f"--previous {folder}: no virtual_points.json (not a change folder)")
        doc = read_series_json(path)
        if doc.get("meta", {}).get("site_id") != site_id:
            raise SlopewatchError(f"--previous {folder}: belongs to site {doc.get('meta', {}).get('site_id')!r}")
        rows += [r for r in doc["rows"] if isinstance(r, dict)]
    return rows


def _write_series(stage: Path, rows: list[dict[str, Any]], site_id: str) -> dict[str, Any]:
    """Per virtual point: robust moving average (display), velocity and acceleration of |dF| over all epochs."""
    from server.pipeline.series import DEFAULT_WINDOW_DAYS, estimate_kinematics, robust_moving_average
    from server.products.series_files import write_series, write_series_png

    def when(row: dict[str, Any]) -> datetime:
        return datetime.fromisoformat(str(row["time_utc"]).replace("Z", "+00:00"))

    dated = sorted((r for r in rows if r.get("time_utc")), key=when)
    if not dated:
        return {"points": 0}
    t0 = when(dated[0])
    out_rows: list[dict[str, Any]] = []
    plot: dict[str, tuple[list[float], list[float], list[float]]] = {}
    summary: dict[str, Any] = {}
    for point in sorted({str(r["point"]) for r in dated}):
        pr = [dict(r) for r in dated if r["point"] == point]
        t = np.array([(when(r) - t0).total_seconds() / 86400.0 for r in pr])
        mag = np.array([np.nan if r.get("magnitude_m") is None else float(r["magnitude_m"]) for r in pr])
        sig = np.array([np.nan if r.get("sigma_m") is None else float(r["sigma_m"]) for r in pr])
        ma = robust_moving_average(t, mag, window_days=7.0)  # seed 002: weekly, for display
        kin = estimate_kinematics(t, mag, sig if bool(np.all(np.isfinite(sig) & (sig > 0))) else None)
        for i, r in enumerate(pr):
            r.update({"smoothed_m": ma.value[i], "smoothed_sigma_m": ma.sigma[i],
                      "gross_error": bool(kin.outlier[i] or ma.rejected[i]),
                      "velocity_m_per_day": kin.velocity[i], "velocity_sigma_m_per_day": kin.velocity_sigma[i],
                      "acceleration_m_per_day2": kin.acceleration[i],
                      "acceleration_sigma_m_per_day2": kin.acceleration_sigma[i]})
        out_rows += pr
        plot[point] = (t.tolist(), mag.tolist(), ma.value.tolist())
        summary[point] = {"epochs": len(pr), "gross_errors": int(np.sum(kin.outlier | ma.rejected)),
                          "latest_smoothed_m": float(ma.value[-1]),
                          "latest_velocity_m_per_day": float(kin.velocity[-1]),
                          "latest_velocity_sigma_m_per_day": float(kin.velocity_sigma[-1]),
                          "latest_note": kin.notes[-1]}
    write_series(stage, "virtual_points_series", out_rows, meta={"site_id": site_id, "window_days": 7.0,
                                                                 "kinematics_window_days": DEFAULT_WINDOW_DAYS})
    write_series_png(stage / "virtual_points_series.png", plot, f"Virtual points, site {site_id}")
    return {"points": len(summary), "per_point": summary}


def _pictures_of(folder: Path, given: list[Path] | None) -> list[Path] | None:
    """The left and right pictures of a surface folder: given, else its report.json inputs (None if absent)."""
    if given is not None:
        for pic in given:
            if not pic.is_file():
                raise SlopewatchError(f"{pic}: no such picture")
        return list(given)
    try:
        inputs = json.loads((folder / "report.json").read_text())["inputs"]
        pics = [Path(inputs["left"]), Path(inputs["right"])]
    except (OSError, KeyError, TypeError, ValueError):
        return None
    return pics if all(p.is_file() for p in pics) else None


def _picture_tracks(args: argparse.Namespace, site: Any, points: list[list[float]], normal: Any = None,
                    ) -> tuple[list[Any] | None, dict[str, Any]]:
    """Virtual points tracked in the pictures (server.pipeline.change.track_points), or why not."""
    import cv2

    from server.pipeline.change import track_points
    from shared.config import load_config
    from shared.config.site import SiteConfig
    from shared.geometry.camera import camera_from_site

    info: dict[str, Any] = {"method": "grid_area_ncc"}
    if not points:
        return None, info
    if args.pictures == "off":
        info["note"] = "--pictures off"
        return None, info
    ref_pics = _pictures_of(args.reference, args.reference_pictures)
    ep_pics = _pictures_of(args.epoch, args.epoch_pictures)
    if ref_pics is None or ep_pics is None:
        info["note"] = "pictures not found (surface report.json inputs); measured on the grids"
        return None, info
    ep_site_path = args.epoch_site
    if ep_site_path is None and (ep_pics[0].parent / "site.toml").is_file():
        ep_site_path = ep_pics[0].parent / "site.toml"
    ep_site = site if ep_site_path is None else load_config(ep_site_path, SiteConfig)
    if ep_site.site_id != site.site_id:
        raise SlopewatchError(f"--epoch-site {ep_site_path}: site {ep_site.site_id!r}, not {site.site_id!r}")
    keys = ("left", "right")
    cams, images = [], []
    for st, pics in ((site, ref_pics), (ep_site, ep_pics)):
        if not all(k in st.cameras and st.cameras[k].orientation is not None for k in keys):
            info["note"] = "site has no oriented 'left' and 'right' cameras; measured on the grids"
            return None, info
        cams.append({k: camera_from_site(st.cameras[k]) for k in keys})
        imgs = {}
        for k, pic in zip(keys, pics, strict=True):
            img = cv2.imread(str(pic), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise SlopewatchError(f"{pic}: not a picture OpenCV can read")
            model = st.cameras[k]
            if img.shape != (model.height_px, model.width_px):
                raise SlopewatchError(f"{pic}: {img.shape[1]} x {img.shape[0]} px, but camera {k!r} is "
                                      f"{model.width_px} x {model.height_px} px")
            imgs[k] = img.astype(np.float32)
        images.append(imgs)
    tracks = track_points(images[0], images[1], cams[0], cams[1], np.asarray(points, dtype=np.float64),
                          normal=normal)  # template grids on the slope plane when the surfaces have one
    info = {"method": "picture_tracking", "reference_pictures": [str(p) for p in ref_pics],
            "epoch_pictures": [str(p) for p in ep_pics],
            "epoch_site": str(ep_site_path) if ep_site_path is not None else str(args.site)}
    return tracks, info


def _epoch_time(folder: Path, meta: dict[str, Any]) -> tuple[str | None, str]:
    """When the epoch was taken: surface.json, else the left picture's capture sidecar named in report.json."""
    for key in ("time_utc", "captured_at_utc"):
        if isinstance(meta.get(key), str):
            return meta[key], f"surface.json {key}"
    try:
        rep = json.loads((folder / "report.json").read_text())
        left = Path(rep["inputs"]["left"])
        for cand in (left, folder / left, Path.cwd() / left):
            side = cand.with_name(cand.name + ".json")
            if side.is_file():
                return str(json.loads(side.read_text())["captured_at_utc"]), f"sidecar {side.name}"
    except (OSError, KeyError, TypeError, ValueError):
        pass
    return None, "unknown (products dated by their creation time)"


def _write_products(stage: Path, result: Any, site: Any, frame: Any, ref_s: Any, ep_meta: dict[str, Any],
                    report: dict[str, Any], tracks: list[Any] | None = None) -> list[dict[str, Any]]:
    """Write every product into the staging folder; returns the virtual-point rows."""
    from server.pipeline.series import displacement_at
    from server.products.geotiff import write_geotiff
    from server.products.maps_png import write_map_png
    from server.products.series_files import write_series
    from server.products.vectors import write_vectors

    crs = ref_s.crs
    tags = {"product": "slopewatch change", "frame": report["frame"], "site_id": site.site_id}
    write_geotiff(stage / "difference.tif", result.difference_m, ref_s.transform, crs, tags=tags,
                  band_names=("normal_difference_m",))
    write_geotiff(stage / "change_mask.tif", result.mask.mask.astype(np.uint8), ref_s.transform, crs, nodata=None,
                  tags=tags, band_names=("changed",))
    g = result.grid
    bands = np.concatenate([g.components_m, g.magnitude_m[None]], axis=0)
    write_geotiff(stage / "displacement.tif", bands, g.transform, crs, tags=tags,
                  band_names=("d1_m", "d2_m", "d3_m", "magnitude_m"))
    date = str(report["epoch_time_utc"] or report["created_utc"])
    labels = ("u along strike (m)", "v down the dip (m)") if frame is not None else ("Easting (m)", "Northing (m)")
    write_map_png(stage / "difference.png", result.difference_m, ref_s.transform,
                  "Surface change along the slope normal", date, units="m", axis_labels=labels)
    main = result.vectors["relaxation"]
    grid_vectors = result.vectors.get(result.grid_source, main)
    radius = float(report.get("virtual_point_radius_m", 2.0))
    write_map_png(stage / "displacement.png", g.magnitude_m, g.transform, "Displacement |dF| (2 x 2 m medians)",
                  date, units="m", cmap="viridis", symmetric=False, axis_labels=labels,
                  vectors=(grid_vectors.start_m[:, :2], grid_vectors.delta_m[:, :2]))
    epsg = site.crs_epsg
    for name, v in result.vectors.items():
        if name == "virtual_points":
            continue
        start, end = v.start_m, v.end_m
        if frame is not None and len(v):
            start, end = frame.to_world(start), frame.to_world(end)
        write_vectors(stage, f"vectors_{name}", start, end, v.quality, v.probability, v.residual_m, epsg,
                      meta={"method": v.method, "site_id": site.site_id})
    rows = []
    points = result.points if result.points is not None else [None] * len(site.virtual_points)
    for i, (vp, pd) in enumerate(zip(site.virtual_points, points, strict=True)):
        if tracks is not None and tracks[i].count >= 3:  # tracked in the pictures: world E, N, Up already
            tr = tracks[i]
            rows.append({"time_utc": date, "point": vp.id, "dx_m": tr.delta_m[0], "dy_m": tr.delta_m[1],
                         "dz_m": tr.delta_m[2], "magnitude_m": tr.magnitude_m,
                         "sigma_m": float(np.linalg.norm(tr.sigma_m)), "count": tr.count})
            continue
        if pd is None:  # no area matcher: fall back to the relaxation vectors around the point
            xyz = np.array([[vp.x_m, vp.y_m, vp.z_m]])
            loc = frame.to_slope(xyz)[0] if frame is not None else xyz[0]
            pd = displacement_at(main.start_m, main.delta_m, (float(loc[0]), float(loc[1])), radius_m=radius)
        delta = np.array(pd.delta_m)
        sigma = np.array(pd.sigma_m)
        if frame is not None and np.all(np.isfinite(delta)):
            delta = frame.vectors_to_world(delta[None])[0]
        rows.append({"time_utc": date, "point": vp.id, "dx_m": delta[0], "dy_m": delta[1], "dz_m": delta[2],
                     "magnitude_m": pd.magnitude_m, "sigma_m": float(np.linalg.norm(sigma)),
                     "count": pd.count})
    write_series(stage, "virtual_points", rows, meta={"site_id": site.site_id, "components": "world E, N, Up",
                                                       "radius_m": radius})
    return rows
