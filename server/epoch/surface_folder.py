"""The epoch surface folder: write every product of one epoch, read one back as a reference.

Layout of DIR (all files written into a staging folder beside DIR, which is renamed to DIR at the end, so
DIR never holds a partial set):
  cloud.ply, cloud.las (cloud.txt + cloud.txt.json)   point cloud in world coordinates (site CRS); which of
                                                      the three: the formats option (text cloud opt-in)
  mesh.ply                                            triangulated slope-frame grid, world coordinates
  surface_map.tif                                     map view (world CRS): height Z, count, spread, precision
  ortho_map.tif                                       map-view orthoimage (RGB)
  surface_slope.tif, ortho_slope.tif                  the same in the slope frame (height along Ze, no CRS)
  surface.json                                        format version, site, slope frame, grid (for --reference)
  report.json                                         points, coverage, timings per stage, QC, versions
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from server.pipeline.stereo_surface import EpochSurface, ReferenceSurface
from server.pipeline.surface import GridSpec, SurfaceGrid
from server.pipeline.triangulate import PointCloud
from server.products.las import write_points_las
from server.products.mesh import write_surface_mesh
from server.products.ply import write_points_ply
from server.products.pointcloud_txt import write_points_txt
from shared.errors import FormatError, SlopewatchError
from shared.fsutil import atomic_write_text, fsync_dir
from shared.geometry.slope_frame import SlopeFrame
from shared.versions import document_version

SURFACE_FORMAT = "slopewatch-surface"
SURFACE_FORMAT_VERSION = 1
CLOUD_FORMATS = ("ply", "las", "txt")
DEFAULT_CLOUD_FORMATS = ("ply", "las")  # the text cloud is opt-in: 6 M lines (~200 MB) at 21 MP


def check_out(out: Path) -> None:
    """Refuse an output folder that exists and is not empty, or whose parent is missing (before computing)."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise SlopewatchError(f"--out {out}: exists and is not an empty folder (products are never overwritten)")
    if not out.parent.is_dir():
        raise SlopewatchError(f"--out {out}: parent folder {out.parent} does not exist")


def staging_dir(out: Path, *, replace: bool = False) -> Path:
    """A fresh staging folder beside out; out must not exist or be empty unless replace (a reprocessed epoch)."""
    if replace:
        out.parent.mkdir(parents=True, exist_ok=True)
    else:
        check_out(out)
    stage = out.parent / f".{out.name}.partial-{os.getpid()}"
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir()
    return stage


def publish(stage: Path, out: Path) -> None:
    """Rename the complete staging folder to its final name (an earlier folder of that name goes after)."""
    old = None
    if out.exists():
        if out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        else:
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            if old.exists():
                shutil.rmtree(old)
            os.replace(out, old)
    os.replace(stage, out)
    fsync_dir(out.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def discard(stage: Path) -> None:
    """Remove a staging folder after a failure."""
    with contextlib.suppress(FileNotFoundError):
        shutil.rmtree(stage)


def jsonable(obj: Any) -> Any:
    """Numbers and containers made JSON-safe: numpy scalars to Python, NaN/inf to None."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def _grid_bands(grid: SurfaceGrid) -> np.ndarray:
    count = grid.count.astype(np.float32)
    count[grid.count == 0] = np.nan
    return np.stack([grid.height_m, count, grid.spread_m, grid.precision_m])


def write_cloud(stage: Path, cloud: PointCloud, site_id: str, crs_epsg: int,
                cloud_formats: Sequence[str] = DEFAULT_CLOUD_FORMATS) -> None:
    """Write the point cloud into the staging folder in cloud_formats (one file each, atomically)."""
    comments = _comments(site_id, crs_epsg)
    if "ply" in cloud_formats:
        write_points_ply(stage / "cloud.ply", cloud.xyz_m, cloud.rgb, cloud.sigma_m, comments)
    if "las" in cloud_formats:
        write_points_las(stage / "cloud.las", cloud.xyz_m, cloud.rgb, cloud.sigma_m, crs_epsg)
    if "txt" in cloud_formats:
        write_points_txt(stage / "cloud.txt", cloud.xyz_m, cloud.rgb, crs_epsg)


def _comments(site_id: str, crs_epsg: int) -> list[str]:
    return [f"site {site_id}", f"crs EPSG:{crs_epsg}", "precision = 1-sigma along the left ray, metres"]


def write_epoch(stage: Path, result: EpochSurface, site_id: str, crs_epsg: int, report: dict[str, Any],
                cloud_formats: Sequence[str] = DEFAULT_CLOUD_FORMATS, *,
                cloud_written: Future[None] | None = None) -> dict[str, str]:
    """Write every product into the staging folder (the cloud in cloud_formats); returns {product: file name}.

    cloud_written: the cloud is being written already (write_cloud started by the caller, e.g. while the
    grids were made): the other products are written meanwhile and the report last, once it has finished.
    The cloud writers stream their points in chunks (las.py, ply.py), so that writing beside the grids adds
    ~0.1 GB, not the 0.24 GB of whole-cloud buffers that took the peak from 2.83 to 3.07 GB in one of three
    runs when the writers ran side by side before (epoch_chain_x1).
    """
    from server.products.geotiff import write_geotiff

    if cloud_written is None:
        write_cloud(stage, result.cloud, site_id, crs_epsg, cloud_formats)
    # the mesh (numpy) beside the rasters (GDAL's deflate)
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="surface-mesh-writer") as pool:
        mesh_job = pool.submit(write_surface_mesh, stage / "mesh.ply", result.slope_grid, _comments(site_id, crs_epsg))
        _write_rasters(stage, result, site_id, crs_epsg, write_geotiff)
        n_vert, n_face = mesh_job.result()
    frame = result.frame
    spec = result.slope_grid.spec
    meta = {
        "format": SURFACE_FORMAT, "format_version": SURFACE_FORMAT_VERSION, "site_id": site_id,
        "crs_epsg": crs_epsg,
        "slope_frame": {"origin_m": [float(v) for v in frame.origin_m],
                        "axes": [[float(v) for v in row] for row in frame.axes]},
        "slope_grid": {"u0_m": spec.u0_m, "v0_m": spec.v0_m, "cell_m": spec.cell_m, "rows": spec.rows,
                       "cols": spec.cols, "file": "surface_slope.tif"},
    }
    atomic_write_text(stage / "surface.json", json.dumps(meta, indent=2) + "\n")
    if cloud_written is not None:
        cloud_written.result()  # its error, if any, is the stage's
    products = {f"cloud_{f}": f"cloud.{f}" for f in CLOUD_FORMATS if f in cloud_formats}
    products.update({"mesh_ply": "mesh.ply", "surface_map": "surface_map.tif", "ortho_map": "ortho_map.tif",
                     "surface_slope": "surface_slope.tif", "ortho_slope": "ortho_slope.tif",
                     "surface_json": "surface.json"})
    report = jsonable({**report, "products": products, "mesh": {"vertices": n_vert, "faces": n_face}})
    atomic_write_text(stage / "report.json", json.dumps(report, indent=2, allow_nan=False) + "\n")
    return products


def _write_rasters(stage: Path, result: EpochSurface, site_id: str, crs_epsg: int,
                   write_geotiff: Callable[..., Any]) -> None:
    """The map-view and slope-frame height and ortho GeoTIFFs."""
    names = ("height_m", "count", "spread_m", "precision_m")
    frame = result.frame
    frame_tags = {"frame": "slope (seed 000 eqs. 1-3): u along Xe, v along Ye, height along Ze",
                  "origin_m": json.dumps([float(v) for v in frame.origin_m]),
                  "axes_rows_xe_ye_ze": json.dumps([[float(v) for v in row] for row in frame.axes]),
                  "site_id": site_id, "world_crs_epsg": str(crs_epsg)}
    write_geotiff(stage / "surface_map.tif", _grid_bands(result.map_grid), result.map_grid.spec.transform(),
                  crs_epsg, band_names=names, tags={"frame": "map view, height = Z", "site_id": site_id})
    write_geotiff(stage / "ortho_map.tif", np.moveaxis(result.map_grid.ortho_rgb, -1, 0),
                  result.map_grid.spec.transform(), crs_epsg, nodata=None, band_names=("red", "green", "blue"))
    write_geotiff(stage / "surface_slope.tif", _grid_bands(result.slope_grid), result.slope_grid.spec.transform(),
                  None, band_names=names, tags=frame_tags)
    write_geotiff(stage / "ortho_slope.tif", np.moveaxis(result.slope_grid.ortho_rgb, -1, 0),
                  result.slope_grid.spec.transform(), None, nodata=None, band_names=("red", "green", "blue"),
                  tags=frame_tags)


def read_surface_meta(folder: Path, label: str = "") -> dict[str, Any]:
    """A surface folder's surface.json, checked for its format and version; label names the option it came from."""
    meta_path = folder / "surface.json"
    if not meta_path.is_file():
        raise SlopewatchError(f"{label}{folder}: no surface.json (not a surface folder)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise FormatError(str(meta_path), "json", str(exc)) from None
    if not isinstance(meta, dict) or meta.get("format") != SURFACE_FORMAT:
        raise FormatError(str(meta_path), "format", f"expected {SURFACE_FORMAT!r}")
    document_version(meta, str(meta_path), SURFACE_FORMAT_VERSION)
    return meta


def read_reference(folder: Path, site_id: str) -> ReferenceSurface:
    """The slope frame and grid of an earlier epoch's folder; refuses another site's or a newer format."""
    from server.products.geotiff import read_geotiff

    meta = read_surface_meta(folder, "--reference ")
    meta_path = folder / "surface.json"
    if meta.get("site_id") != site_id:
        raise SlopewatchError(f"--reference {folder}: belongs to site {meta.get('site_id')!r}, not {site_id!r}")
    try:
        fr = meta["slope_frame"]
        g = meta["slope_grid"]
        frame = SlopeFrame(np.array(fr["origin_m"], float), np.array(fr["axes"], float))
        spec = GridSpec(float(g["u0_m"]), float(g["v0_m"]), float(g["cell_m"]), int(g["rows"]), int(g["cols"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise FormatError(str(meta_path), "slope_frame/slope_grid", f"incomplete: {exc}") from None
    raster = read_geotiff(folder / str(g.get("file", "surface_slope.tif")), band=None)
    bands = raster.array
    if bands.shape[-2:] != (spec.rows, spec.cols):
        raise FormatError(str(meta_path), "slope_grid", f"grid {spec.rows}x{spec.cols} does not match the GeoTIFF")
    height = bands[0].astype(np.float32)
    count = np.nan_to_num(bands[1], nan=0.0).astype(np.int32)
    empty = np.zeros((spec.rows, spec.cols, 3), np.uint8)
    grid = SurfaceGrid(spec, frame, height, count, bands[2].astype(np.float32), bands[3].astype(np.float32), empty)
    return ReferenceSurface(frame, grid)
