"""build_surface: one epoch's surface model, point cloud and mesh from its stereo pair (DESIGN steps 3-6)."""

from __future__ import annotations

import json
import platform
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from server.epoch.files import read_picture
from server.epoch.refusals import EpochRefused
from server.epoch.results import SurfaceResult, products_in
from server.epoch.surface_folder import (
    CLOUD_FORMATS,
    DEFAULT_CLOUD_FORMATS,
    check_out,
    discard,
    publish,
    read_reference,
    staging_dir,
    write_cloud,
    write_epoch,
)
from server.pipeline.heap import limit_arenas
from server.pipeline.match import MatchParams
from server.pipeline.stereo_surface import SurfaceParams, surface_from_pair
from server.pipeline.subpixel import SubpixelParams
from server.pipeline.surface import NEIGHBOUR_WEIGHT
from server.pipeline.triangulate import PointCloud
from shared import __version__
from shared.config.site import SiteConfig
from shared.errors import SlopewatchError
from shared.fsutil import atomic_write_text, sha256_file
from shared.geometry.camera import Camera, camera_from_site

REPORT_FORMAT = "slopewatch-surface-report"
REPORT_FORMAT_VERSION = 1


@dataclass(frozen=True)
class SurfaceOptions:
    """How the surface is built (the `pipeline surface` options; server.toml sets point_spacing_px)."""

    left_camera: str = "left"
    right_camera: str = "right"
    cell_m: float | None = None
    cell_height: Literal["plane", "median"] = "plane"
    cell_neighbour_weight: float = NEIGHBOUR_WEIGHT
    grid_step_px: int = 1
    max_median_sigma_px: float = 0.2
    rectify_frame: Literal["centre", "fit"] = "centre"
    band: Literal["pyramid", "features"] = "pyramid"
    lsm_window_px: int = SubpixelParams().window_px
    lsm_prefilter_px: float = SubpixelParams().prefilter_sigma_px
    island_min_px: int = MatchParams().segment_min_px or 0
    cloud_formats: tuple[str, ...] = DEFAULT_CLOUD_FORMATS  # the text cloud (6 M lines at 21 MP) is opt-in

    def check(self) -> None:
        """Refuse values out of range, naming the option."""
        if self.cell_m is not None and not self.cell_m > 0:
            raise SlopewatchError(f"--cell-m {self.cell_m}: expected a positive cell size in metres")
        if not 1 <= self.grid_step_px <= 64:
            raise SlopewatchError(f"--grid-step-px {self.grid_step_px}: expected 1..64")
        if not self.max_median_sigma_px > 0:
            raise SlopewatchError(f"--max-median-sigma-px {self.max_median_sigma_px}: expected a positive value")
        if not (3 <= self.lsm_window_px <= 31 and self.lsm_window_px % 2 == 1):
            raise SlopewatchError(f"--lsm-window-px {self.lsm_window_px}: expected an odd number of pixels, 3..31")
        if not 0 <= self.lsm_prefilter_px <= 3:
            raise SlopewatchError(f"--lsm-prefilter-px {self.lsm_prefilter_px}: expected 0 (off) .. 3 px")
        if not 0 <= self.cell_neighbour_weight <= 1:
            raise SlopewatchError(f"--cell-neighbour-weight {self.cell_neighbour_weight}: expected 0 (own points "
                                  "only) .. 1")
        unknown = [f for f in self.cloud_formats if f not in CLOUD_FORMATS]
        if unknown or len(set(self.cloud_formats)) != len(self.cloud_formats):
            raise SlopewatchError(f"--formats {','.join(self.cloud_formats)}: expected point cloud formats from "
                                  f"{', '.join(CLOUD_FORMATS)}, each once")
        if not 0 <= self.island_min_px <= 1_000_000:
            raise SlopewatchError(f"--island-min-px {self.island_min_px}: expected 0 (keep islands) .. 1000000 px")

    def params(self) -> SurfaceParams:
        """The pipeline's SurfaceParams for these options."""
        base = SurfaceParams()
        subpixel = replace(base.match.subpixel, window_px=self.lsm_window_px,
                           prefilter_sigma_px=self.lsm_prefilter_px)
        match = replace(base.match, subpixel=subpixel, segment_min_px=self.island_min_px or None)
        return replace(base, cell_m=self.cell_m, grid_step_px=self.grid_step_px,
                       max_median_sigma_px=self.max_median_sigma_px, rectify_frame=self.rectify_frame,
                       band=self.band, cell_height=self.cell_height,
                       cell_neighbour_weight=self.cell_neighbour_weight, match=match)


def oriented_camera(site: SiteConfig, key: str, option: str = "camera") -> Camera:
    """A site camera with its orientation; a camera without one is a refusal naming what to run."""
    if key not in site.cameras:
        raise SlopewatchError(f"--{option} '{key}': site '{site.site_id}' has cameras {sorted(site.cameras)}")
    if site.cameras[key].orientation is None:
        raise EpochRefused(f"camera {key!r} has no [cameras.{key}.orientation] in site.toml: orient the cameras "
                           "first (slopewatch pipeline resect / orient-pair)", "no_orientation")
    return camera_from_site(site.cameras[key])


def build_surface(site: SiteConfig, left: Path, right: Path, out: Path, options: SurfaceOptions | None = None, *,
                  reference_surface: Path | None = None, replace_out: bool = False) -> SurfaceResult:
    """Surface of one pair with the cameras of `site` (the epoch's, i.e. stabilised, orientations).

    With reference_surface (an earlier surface folder) the epoch is gridded in its slope frame and grid and
    matched in the band it predicts. Writes out (staged beside it, renamed when complete); refuses a
    non-empty out before computing unless replace_out.
    """
    o = options or SurfaceOptions()
    o.check()
    limit_arenas()  # the strips matched in threads would otherwise leave fragmented arenas to the grids (heap.py)
    t_start = time.perf_counter()
    left_cam = oriented_camera(site, o.left_camera, "left-camera")
    right_cam = oriented_camera(site, o.right_camera, "right-camera")
    if not replace_out:
        check_out(out)  # refuse a non-empty --out now, not after minutes of matching
    # the two pictures decode (and the reference reads) side by side: OpenCV and GDAL release the GIL; the
    # first error in the order left, right, reference is the one reported, as one after the other
    with ThreadPoolExecutor(max_workers=3, thread_name_prefix="surface-read") as readers:
        left_job = readers.submit(read_picture, left, "left picture")
        right_job = readers.submit(read_picture, right, "right picture")
        ref_job = (None if reference_surface is None
                   else readers.submit(read_reference, reference_surface, site.site_id))
        left_img, right_img = left_job.result(), right_job.result()
        reference = None if ref_job is None else ref_job.result()
    aoi: list[NDArray[np.float64]] = [np.array(p.vertices_px, float) for p in site.areas_of_interest
                                      if p.camera == o.left_camera]
    t_load = time.perf_counter() - t_start
    stage = staging_dir(out, replace=replace_out)
    # the cloud is written in a thread while the grids are made (the stage reports success only after
    # publish, when every file is complete and in place)
    writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="surface-cloud-writer")
    cloud_job: list[Future[None]] = []
    cloud_s: dict[str, float] = {}

    def write_cloud_timed(cloud: PointCloud) -> None:
        t = time.perf_counter()
        write_cloud(stage, cloud, site.site_id, site.crs_epsg, o.cloud_formats)
        cloud_s["cloud_write_s"] = time.perf_counter() - t

    def write_cloud_meanwhile(cloud: PointCloud) -> None:
        cloud_job.append(writer.submit(write_cloud_timed, cloud))

    try:
        result = surface_from_pair(left_img, right_img, left_cam, right_cam, site.depth_range_m, o.params(),
                                   reference=reference, aoi_polygons_px=aoi, on_cloud=write_cloud_meanwhile)
        t0 = time.perf_counter()
        timings = {"load_s": t_load, **result.timings_s}
        report: dict[str, Any] = {
            "format": REPORT_FORMAT, "format_version": REPORT_FORMAT_VERSION,
            "site_id": site.site_id, "crs_epsg": site.crs_epsg,
            "inputs": {"left": str(left), "right": str(right), "left_sha256": sha256_file(left),
                       "right_sha256": sha256_file(right),
                       "reference": None if reference_surface is None else str(reference_surface),
                       "image_px": [int(left_img.shape[1]), int(left_img.shape[0])]},
            "points": len(result.cloud),
            "coverage": {"measured_fraction_of_overlap": result.qc["measured_fraction_of_overlap"],
                         "slope_grid_cells_filled": result.slope_grid.coverage},
            "qc": result.qc,
            "versions": {"slopewatch": __version__, "opencv": cv2.__version__, "numpy": np.__version__,
                         "python": platform.python_version()},
            "timings_s": timings,
        }
        write_epoch(stage, result, site.site_id, site.crs_epsg, report, o.cloud_formats,
                    cloud_written=cloud_job[0] if cloud_job else None)
        timings["write_s"] = time.perf_counter() - t0  # what is left after the grids
        timings.update(cloud_s)  # the cloud's writing, beside the grids
        timings["total_s"] = time.perf_counter() - t_start
        rounded = {k: round(v, 3) for k, v in timings.items()}
        # the report again with the write timing (the folder is still private)
        on_disk = json.loads((stage / "report.json").read_text())
        on_disk["timings_s"] = rounded
        atomic_write_text(stage / "report.json", json.dumps(on_disk, indent=2, allow_nan=False) + "\n")
        publish(stage, out)
    except BaseException:
        writer.shutdown(wait=True, cancel_futures=True)  # nothing may still write into the folder removed
        discard(stage)
        raise
    finally:
        writer.shutdown(wait=True)
    coverage = {k: float(v) for k, v in on_disk["coverage"].items()}
    return SurfaceResult(folder=out, points=len(result.cloud), coverage=coverage, qc=on_disk["qc"],
                         timings_s=rounded, report=on_disk, products=products_in(out, out.name))
