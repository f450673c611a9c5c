"""The change products of one epoch, and its virtual points' displacement (the series rows).

Written into the change folder:
  difference.tif / difference.png       difference along the slope normal after co-registration (m), grid frame
  change_mask.tif                        1 = changed (5 cm or k sigma, per cell, smoothed or in a quarter of
                                         the cells within 2 m; minimum area), grid frame
  displacement.tif / displacement.png    2 x 2 m grid medians: bands d1, d2, d3 (grid frame), magnitude
  difference_map.tif, change_mask_map.tif, displacement_map.tif
                                         the same in the map view (the site's EPSG, north up; displacement bands
                                         dE, dN, dUp, magnitude), written when the grids are in the slope frame,
                                         whose rasters carry the frame (origin, axes, world EPSG) in their tags
  vectors_relaxation.{geojson,csv}       seed 000 matcher, world coordinates (site CRS, named in the GeoJSON)
  vectors_area.{geojson,csv}             seed 001 area-correlation matcher (comparison)
  vectors_icp_voxels.{geojson,csv}       seed 001 ICP-Matching in 10 m voxels (comparison)
  virtual_points.{csv,json}              displacement at the site's virtual points (this epoch's series rows)
  virtual_points_series.{csv,json,png}   with earlier rows: all epochs, robust weekly moving average (seed 002)
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from server.epoch.results import PointDisplacement
from server.pipeline.grid import sample_bilinear
from server.pipeline.map_view import cell_centres, map_grid_for, to_map_view, world_of_cells
from server.pipeline.series import displacement_at
from server.products.geotiff import write_geotiff
from server.products.maps_png import write_map_png
from server.products.series_files import write_series as write_series_files
from server.products.series_files import write_series_png
from server.products.vectors import write_vectors
from shared.config.site import SiteConfig
from shared.geometry.slope_frame import SlopeFrame

MASK_NODATA = 255
WRITE_THREADS = 2  # products written side by side (the files do not depend on it)


def frame_tags(site: SiteConfig, frame: SlopeFrame | None, frame_name: str) -> dict[str, str]:
    """GeoTIFF tags of a change raster; in the slope frame they define it (origin, axes, world EPSG)."""
    tags = {"product": "slopewatch change", "frame": frame_name, "site_id": site.site_id,
            "world_crs_epsg": str(site.crs_epsg)}
    if frame is not None:
        tags.update({"frame": "slope (seed 000 eqs. 1-3): u along Xe, v along Ye, height along Ze",
                     "origin_m": json.dumps([float(v) for v in frame.origin_m]),
                     "axes_rows_xe_ye_ze": json.dumps([[float(v) for v in row] for row in frame.axes])})
    return tags


def _finite(value: Any) -> float | None:
    return float(value) if value is not None and math.isfinite(float(value)) else None


def point_displacements(result: Any, site: SiteConfig, frame: SlopeFrame | None, tracks: list[Any] | None,
                        date: str, radius_m: float) -> list[PointDisplacement]:
    """Each virtual point's displacement since the reference, world E, N, Up: the one implementation.

    Tracked in the stereo pictures when at least 3 templates were found (server.pipeline.change.track_points),
    else the median of the area-correlation chips within the radius (measure_change's points), else the
    median of the relaxation vectors within the radius (seed 001's grid medians at a point).
    """
    zones = {vp.id: vp.zone for vp in site.virtual_points}
    main = result.vectors["relaxation"]
    measured = result.points if result.points is not None else [None] * len(site.virtual_points)
    out = []
    for i, (vp, pd) in enumerate(zip(site.virtual_points, measured, strict=True)):
        if tracks is not None and tracks[i].count >= 3:  # tracked in the pictures: world E, N, Up already
            tr = tracks[i]
            out.append(PointDisplacement(vp.id, zones[vp.id], date, _finite(tr.delta_m[0]), _finite(tr.delta_m[1]),
                                         _finite(tr.delta_m[2]), _finite(tr.magnitude_m),
                                         _finite(float(np.linalg.norm(tr.sigma_m))), int(tr.count),
                                         "picture_tracking"))
            continue
        method = "area_chips"
        if pd is None:
            xyz = np.array([[vp.x_m, vp.y_m, vp.z_m]])
            loc = frame.to_slope(xyz)[0] if frame is not None else xyz[0]
            pd = displacement_at(main.start_m, main.delta_m, (float(loc[0]), float(loc[1])), radius_m=radius_m)
            method = "relaxation_vectors"
        delta = np.array(pd.delta_m, dtype=np.float64)
        if frame is not None and np.all(np.isfinite(delta)):
            delta = frame.vectors_to_world(delta[None])[0]
        out.append(PointDisplacement(vp.id, zones[vp.id], date, _finite(delta[0]), _finite(delta[1]),
                                     _finite(delta[2]), _finite(pd.magnitude_m),
                                     _finite(float(np.linalg.norm(np.array(pd.sigma_m)))), int(pd.count), method))
    return out


def _heights_at(height: np.ndarray, transform: Any, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear heights of a grid (GDAL affine transform) at grid coordinates x, y."""
    a, b, c, d, e, f = tuple(transform)[:6]
    inv = np.linalg.inv(np.array([[a, b], [d, e]], np.float64))
    col = inv[0, 0] * (x - c) + inv[0, 1] * (y - f) - 0.5
    row = inv[1, 0] * (x - c) + inv[1, 1] * (y - f) - 0.5
    return sample_bilinear(np.asarray(height, np.float64), col, row)


def _map_tags(site: SiteConfig, tags: dict[str, str]) -> dict[str, str]:
    return {"product": "slopewatch change", "frame": "map view (site CRS), north up", "site_id": site.site_id,
            "slope_frame_origin_m": tags["origin_m"], "slope_frame_axes": tags["axes_rows_xe_ye_ze"]}


def write_difference_map_view(stage: Path, difference: Any, mask: Any, site: SiteConfig, frame: SlopeFrame,
                              ref_s: Any, tags: dict[str, str]) -> None:
    """difference_map.tif and change_mask_map.tif: the slope-frame difference and mask in the site CRS."""
    map_tags = _map_tags(site, tags)
    height = np.asarray(ref_s.array[0], np.float64)
    transform = tuple(ref_s.transform)[:6]
    xyz = world_of_cells(transform, height, frame.to_world)
    cell = float(abs(transform[0]))
    grid = map_grid_for(xyz[:, :2], cell)
    diff = to_map_view(np.asarray(difference, np.float64).ravel()[None], xyz[:, :2], grid)[0]
    write_geotiff(stage / "difference_map.tif", diff, grid.transform(), site.crs_epsg, tags=map_tags,
                  band_names=("normal_difference_m",))
    flags = np.where(np.isfinite(height), mask.mask.astype(np.float64), np.nan).ravel()
    on_map = to_map_view(flags[None], xyz[:, :2], grid, reduce="max")[0]
    write_geotiff(stage / "change_mask_map.tif", np.where(np.isfinite(on_map), on_map, MASK_NODATA).astype(np.uint8),
                  grid.transform(), site.crs_epsg, nodata=MASK_NODATA, tags=map_tags, band_names=("changed",))


def write_displacement_map_view(stage: Path, g: Any, site: SiteConfig, frame: SlopeFrame, ref_s: Any,
                                tags: dict[str, str]) -> None:
    """displacement_map.tif: the 2 x 2 m displacement grid's world components (dE, dN, dUp) in the site CRS."""
    map_tags = _map_tags(site, tags)
    height = np.asarray(ref_s.array[0], np.float64)
    transform = tuple(ref_s.transform)[:6]
    u, v = cell_centres(tuple(g.transform), g.magnitude_m.shape)
    h = _heights_at(height, transform, u, v)
    uvh = np.stack([u.ravel(), v.ravel(), h.ravel()], axis=1)
    world = np.full_like(uvh, np.nan)
    ok = np.isfinite(uvh).all(axis=1)
    world[ok] = frame.to_world(uvh[ok])
    comps = np.asarray(g.components_m, np.float64).reshape(3, -1).T
    enu = np.full_like(comps, np.nan)
    good = np.isfinite(comps).all(axis=1)
    if good.any():
        enu[good] = frame.vectors_to_world(comps[good])
    bands = np.vstack([enu.T, np.asarray(g.magnitude_m, np.float64).ravel()[None]])
    coarse = abs(float(next(iter(g.transform))))
    if np.isfinite(world[:, :2]).all(axis=1).any():
        dgrid = map_grid_for(world[:, :2], coarse)
        write_geotiff(stage / "displacement_map.tif", to_map_view(bands, world[:, :2], dgrid), dgrid.transform(),
                      site.crs_epsg, tags=map_tags, band_names=("dE_m", "dN_m", "dUp_m", "magnitude_m"))


def write_map_view(stage: Path, result: Any, site: SiteConfig, frame: SlopeFrame, ref_s: Any,
                   tags: dict[str, str]) -> None:
    """difference_map.tif, change_mask_map.tif, displacement_map.tif: the slope-frame rasters in the site CRS."""
    write_difference_map_view(stage, result.difference_m, result.mask, site, frame, ref_s, tags)
    write_displacement_map_view(stage, result.grid, site, frame, ref_s, tags)


def _labels(frame: SlopeFrame | None) -> tuple[str, str]:
    return ("u along strike (m)", "v down the dip (m)") if frame is not None else ("Easting (m)", "Northing (m)")


def write_difference_products(stage: Path, difference: Any, mask: Any, site: SiteConfig, frame: SlopeFrame | None,
                              ref_s: Any, date: str, tags: dict[str, str]) -> None:
    """difference.tif, change_mask.tif, difference.png and their map views: what needs only the difference
    and the change mask (written while the matchers still run: compare_with_reference)."""
    write_geotiff(stage / "difference.tif", difference, ref_s.transform, ref_s.crs, tags=tags,
                  band_names=("normal_difference_m",))
    write_geotiff(stage / "change_mask.tif", mask.mask.astype(np.uint8), ref_s.transform, ref_s.crs, nodata=None,
                  tags=tags, band_names=("changed",))
    if frame is not None:
        write_difference_map_view(stage, difference, mask, site, frame, ref_s, tags)
    write_map_png(stage / "difference.png", difference, ref_s.transform, "Surface change along the slope normal",
                  date, units="m", axis_labels=_labels(frame))


def write_products(stage: Path, result: Any, site: SiteConfig, frame: SlopeFrame | None, ref_s: Any, date: str,
                   tags: dict[str, str], points: list[PointDisplacement], radius_m: float,
                   difference_written: bool = False) -> None:
    """Write every product (module text) into the staging folder (difference_written: all but those of
    write_difference_products, already there).

    The files are independent: they are written side by side in WRITE_THREADS threads (GDAL's encoding and
    numpy release the GIL, so the rasters overlap the Python-bound vectors and maps); the PNG maps are drawn
    one after the other in one job (matplotlib is not made for concurrent drawing).
    """
    g = result.grid

    def displacement_raster() -> None:
        bands = np.concatenate([g.components_m, g.magnitude_m[None]], axis=0)
        write_geotiff(stage / "displacement.tif", bands, g.transform, ref_s.crs, tags=tags,
                      band_names=("d1_m", "d2_m", "d3_m", "magnitude_m"))

    def maps() -> None:
        if not difference_written:
            write_difference_products(stage, result.difference_m, result.mask, site, frame, ref_s, date, tags)
        grid_vectors = result.vectors.get(result.grid_source, result.vectors["relaxation"])
        write_map_png(stage / "displacement.png", g.magnitude_m, g.transform, "Displacement |dF| (2 x 2 m medians)",
                      date, units="m", cmap="viridis", symmetric=False, axis_labels=_labels(frame),
                      vectors=(grid_vectors.start_m[:, :2], grid_vectors.delta_m[:, :2]))

    def vectors(name: str, vec: Any) -> Callable[[], None]:
        def write() -> None:
            start, end = vec.start_m, vec.end_m
            if frame is not None and len(vec):
                start, end = frame.to_world(start), frame.to_world(end)
            write_vectors(stage, f"vectors_{name}", start, end, vec.quality, vec.probability, vec.residual_m,
                          site.crs_epsg, meta={"method": vec.method, "site_id": site.site_id})
        return write

    def series() -> None:
        write_series_files(stage, "virtual_points", [p.row() for p in points],
                           meta={"site_id": site.site_id, "components": "world E, N, Up", "radius_m": radius_m})

    jobs: list[Callable[[], None]] = [maps]
    if frame is not None:
        view_frame = frame
        jobs.append(lambda: write_displacement_map_view(stage, g, site, view_frame, ref_s, tags))
    jobs.append(displacement_raster)
    # the largest vector sets first: the pool's two threads then end close together
    named = sorted(((n, v) for n, v in result.vectors.items() if n != "virtual_points"), key=lambda nv: -len(nv[1]))
    jobs += [vectors(name, vec) for name, vec in named]
    jobs.append(series)
    with ThreadPoolExecutor(max_workers=WRITE_THREADS) as pool:
        done = [pool.submit(job) for job in jobs]
        for job in done:
            job.result()


def write_series(stage: Path, rows: list[dict[str, Any]], site_id: str) -> dict[str, Any]:
    """Per virtual point: robust moving average (display), velocity and acceleration of |dF| over all epochs."""
    from datetime import datetime

    from server.pipeline.series import DEFAULT_WINDOW_DAYS, estimate_kinematics, robust_moving_average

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
    write_series_files(stage, "virtual_points_series", out_rows,
                       meta={"site_id": site_id, "window_days": 7.0, "kinematics_window_days": DEFAULT_WINDOW_DAYS})
    write_series_png(stage / "virtual_points_series.png", plot, f"Virtual points, site {site_id}")
    return {"points": len(summary), "per_point": summary}
