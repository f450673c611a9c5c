"""One epoch against the reference: co-register on stable ground, difference, change mask, vectors, grids.

Pure: both epochs come in as `EpochGrid`s on one grid (the command resamples and does the I/O).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, TypeVar

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from server.pipeline.aggregate import CubicField, DisplacementGrid, fit_cubic_field, grid_medians
from server.pipeline.area_correlation import (
    AreaChips,
    AreaCorrelationParams,
    AreaMatches,
    area_chips,
    area_correlation,
    area_match,
    area_vectors,
    fill_gaps,
)
from server.pipeline.change_mask import ChangeMask, ChangeMaskParams, change_mask
from server.pipeline.coregister import CoregistrationResult, coregister_dem
from server.pipeline.correspond import EpochGrid, MatchParams, Vectors, match_correspondences
from server.pipeline.dem_difference import NMAD_SCALE, DiffStats, diff_stats, normal_difference
from server.pipeline.grid import BoolArray, FloatArray, shift_bilinear
from server.pipeline.icp import (
    IcpError,
    IcpFit,
    IcpParams,
    VoxelIcpParams,
    grid_points_indexed,
    grid_to_points,
    icp_point_to_plane,
    voxel_icp_vectors,
    voxel_vectors_consistent,
)
from server.pipeline.nuth_kaab import NuthKaabParams, apply_shift
from server.pipeline.series import MEDIAN_SE, PointDisplacement, displacement_at
from server.pipeline.similarity import refine_translation, subpixel_peak
from shared.geometry.camera import Camera
from shared.geometry.intersection import intersect_rays

_T = TypeVar("_T")
MATCHERS = ("relaxation", "area", "icp_voxels", "virtual_points")  # the order of ChangeResult.vectors


@dataclass(frozen=True)
class ChangeParams:
    """Settings of the change stage."""

    coregister: bool = True
    nuth_kaab: NuthKaabParams = field(default_factory=NuthKaabParams)
    icp_qc: bool = True
    icp_max_points: int = 20_000
    mask: ChangeMaskParams = field(default_factory=ChangeMaskParams)
    match: MatchParams = field(default_factory=MatchParams)
    area: AreaCorrelationParams | None = field(default_factory=AreaCorrelationParams)
    aggregate_cell_m: float = 2.0  # seed 001 sect. 4.2: medians in 2 x 2 m cells
    match_dilation_m: float = 1.0  # features are searched up to 1 m around changed cells
    voxel_icp: VoxelIcpParams | None = field(default_factory=VoxelIcpParams)
    # virtual points: chips within 6 m. The twin's 0.56 m grids hold a point in every other cell; a 2 m disc
    # gave a handful of chips, a 6 m one ~50 at 2-cell spacing (median error 5 vs 7 cm on /tmp/demo2)
    point_radius_m: float = 6.0
    point_min_valid: float = 0.95  # a virtual point's chips must lie on data: stereo holes move unlike ground
    fill_gap_cells: int = 3  # matchers see grids with gaps <= 3 cells interpolated (fill_gaps); 0 = raw grids
    grid_min_vectors: int = 20  # the displacement grid takes the relaxation vectors, the area ones below this
    threads: int = 2  # the vector matchers run side by side (results do not depend on it)
    seed: int = 0


@dataclass(frozen=True)
class ChangeResult:
    """Everything one epoch's comparison produces (arrays on the reference grid)."""

    aligned: EpochGrid
    coreg: CoregistrationResult | None
    icp: IcpFit | None
    difference_m: FloatArray
    stable_before: DiffStats
    stable_after: DiffStats
    area_after: DiffStats | None
    mask: ChangeMask
    vectors: dict[str, Vectors]
    grid: DisplacementGrid
    cubic: CubicField | None
    notes: list[str]
    points: list[PointDisplacement] | None = None  # per virtual point, in the order given (plane frame)
    grid_source: str = "relaxation"  # matcher whose vectors went into the grid and the cubic field
    ortho_check: dict[str, Any] | None = None  # coregister.ortho_agreement (issue #29.2)
    timings_s: dict[str, float] = field(default_factory=dict)  # wall time per step (matchers: each its own)


def _shift_epoch(epoch: EpochGrid, coreg: CoregistrationResult, height: FloatArray | None = None,
                 move_ortho: bool = True) -> EpochGrid:
    ortho = shift_bilinear(epoch.ortho, coreg.fit.x_px, coreg.fit.y_px) if move_ortho else epoch.ortho
    return EpochGrid(height=coreg.aligned if height is None else height, ortho=ortho, geometry=epoch.geometry)


def _timed_part(chips: AreaChips, part: slice) -> tuple[AreaMatches, float]:
    """area_match of one part of the chips, and the seconds it took."""
    start = time.perf_counter()
    return area_match(chips, part), time.perf_counter() - start


def _icp_qc(reference: EpochGrid, aligned: EpochGrid, stable: BoolArray, p: ChangeParams) -> IcpFit:
    tgt, normals = grid_to_points(reference.height, reference.geometry, stable)
    src, _ = grid_to_points(aligned.height, aligned.geometry, stable)
    if len(src) > p.icp_max_points:
        pick = np.random.default_rng(p.seed).choice(len(src), p.icp_max_points, replace=False)
        src = src[pick]
    cell = min(reference.geometry.pixel_size_m())
    return icp_point_to_plane(src, tgt, normals, IcpParams(max_distance_m=max(3 * cell, 0.5)))


def _voxel_vectors(reference: EpochGrid, aligned: EpochGrid, changed: BoolArray, p: VoxelIcpParams) -> Vectors:
    """Seed 001's ICP-Matching in voxels on the two surfaces' cell points."""
    ref_pts, ref_n, rows, cols = grid_points_indexed(reference.height, reference.geometry)
    ep_pts, _ = grid_to_points(aligned.height, aligned.geometry)
    start, end, rms = voxel_icp_vectors(ref_pts, ref_n, changed[rows, cols], ep_pts, p)
    keep = voxel_vectors_consistent(start, end, p)
    return Vectors(start_m=start[keep], end_m=end[keep], quality=rms[keep], probability=np.ones(int(keep.sum())),
                   residual_m=rms[keep], method="voxel_icp_seed001",
                   stats={"voxels": float(len(rms)), "median_test_rejected": float(len(rms) - keep.sum())})


def point_vectors(reference: EpochGrid, aligned: EpochGrid, points_xy: FloatArray, radius_m: float,
                  params: AreaCorrelationParams | None = None, min_valid: float = 0.95) -> Vectors:
    """Area-correlation vectors on a dense grid inside discs around given plane points (virtual points).

    Independent of the change mask: a landslide block translating along its own surface barely changes the
    surface height, yet its virtual points must still get a displacement every epoch.
    """
    p = params or AreaCorrelationParams()
    rows, cols = reference.height.shape
    a, b, c, d, e, f = reference.geometry.transform
    rr, cc = np.mgrid[0:rows, 0:cols]
    x = a * (cc + 0.5) + b * (rr + 0.5) + c
    y = d * (cc + 0.5) + e * (rr + 0.5) + f
    region = np.zeros((rows, cols), dtype=bool)
    for px, py in points_xy:
        region |= (x - px) ** 2 + (y - py) ** 2 <= radius_m * radius_m
    # denser chips, and a lower acceptance: a virtual point's few chips are medianed (displacement_at)
    dense = AreaCorrelationParams(**{**p.__dict__, "spacing_px": max(1, p.spacing_px // 3),
                                     "min_rho": min(p.min_rho, 0.5), "min_valid": max(p.min_valid, min_valid)})
    return area_correlation(reference, aligned, region, dense)


def point_displacements(vectors: Vectors, points_xy: FloatArray, radius_m: float) -> list[PointDisplacement]:
    """Robust displacement of each point: component-wise median of the vectors starting within radius_m."""
    return [displacement_at(vectors.start_m, vectors.delta_m, (float(x), float(y)), radius_m=radius_m)
            for x, y in points_xy]


def _gap_filled(grid: EpochGrid, max_gap_cells: int) -> EpochGrid:
    if max_gap_cells <= 0:
        return grid
    return EpochGrid(height=fill_gaps(grid.height, max_gap_cells), ortho=fill_gaps(grid.ortho, max_gap_cells),
                     geometry=grid.geometry)


def measure_change(reference: EpochGrid, epoch: EpochGrid, stable: BoolArray, area: BoolArray | None = None,
                   params: ChangeParams | None = None, points_xy: FloatArray | None = None,
                   after_mask: Callable[[FloatArray, ChangeMask], None] | None = None) -> ChangeResult:
    """Compare epoch with reference (same grid); stable cells drive co-registration and sigma.

    after_mask(difference, mask), when given, runs beside the matchers as soon as the change mask is there
    (the products that need nothing else are written meanwhile); its error is raised when all is collected.
    """
    p = params or ChangeParams()
    if reference.height.shape != epoch.height.shape:
        raise ValueError("reference and epoch must be on one grid")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    notes: list[str] = []
    ok = np.isfinite(reference.height) & np.isfinite(epoch.height)
    if not (stable & ok).any():
        raise ValueError("no stable area left where both surface models have data")
    coreg = None
    aligned = epoch
    ortho_check: dict[str, Any] | None = None
    move_ortho = True
    jobs: dict[str, Future[Vectors]] = {}

    def timed(name: str, job: Callable[[], _T]) -> _T:
        start = time.perf_counter()
        out = job()
        timings[f"{name}_s"] = time.perf_counter() - start
        return out

    # the steps run as soon as their inputs are there, side by side (their bulk numpy, OpenCV and k-d tree work
    # releases the GIL), each on its own inputs, and are collected in a fixed order: the gap filling beside the
    # co-registration; the area matcher and the virtual points (they need neither the ICP check nor the change
    # mask) beside the ICP check and the change mask; then the relaxation and voxel matchers
    with ThreadPoolExecutor(max_workers=max(1, p.threads)) as pool:
        # matchers work on gap-filled grids (filled before the co-registration shift: bilinear shifting spreads
        # every hole to its neighbours); differences and statistics stay on the measured cells
        ref_fill = pool.submit(_gap_filled, reference, p.fill_gap_cells)
        ep_fill = pool.submit(_gap_filled, epoch, p.fill_gap_cells) if p.fill_gap_cells > 0 else None
        if p.coregister:
            coreg = coregister_dem(reference.height, epoch.height, reference.geometry, stable, p.nuth_kaab,
                                   orthos=(reference.ortho, epoch.ortho))
            if coreg.fit.x_px or coreg.fit.y_px:  # the orthoimage moves only when its own shift agrees (#29.2)
                ortho_check = coreg.ortho_check
                move_ortho = bool(ortho_check and ortho_check["agrees"])
            aligned = _shift_epoch(epoch, coreg, move_ortho=move_ortho)
        timings["coregister_s"] = time.perf_counter() - t0
        t_match = time.perf_counter()
        ref_m, ep_m = ref_fill.result(), aligned
        if ep_fill is not None:
            ep_m = ep_fill.result()
            if coreg is not None:
                ep_m = _shift_epoch(ep_m, coreg, apply_shift(ep_m.height, coreg.fit), move_ortho=move_ortho)
        chips: AreaChips | None = None
        area_parts: list[Future[tuple[AreaMatches, float]]] = []
        if p.area is not None:
            # seed 001's area matcher over the whole area of interest, not only the changed cells: a slide moving
            # along its own surface barely changes the height along the normal, so the change mask misses it.
            # Its chips are matched in p.threads parts side by side (each chip's result is its own), so that
            # the longest job of the stage no longer sets its pace
            start = time.perf_counter()
            chips = area_chips(ref_m, ep_m, area, p.area)
            area_s = time.perf_counter() - start
            area_parts = [pool.submit(_timed_part, chips, part) for part in chips.parts(p.threads)]
        if points_xy is not None and len(points_xy):
            chosen = points_xy
            jobs["virtual_points"] = pool.submit(timed, "virtual_points", lambda: point_vectors(
                ref_m, ep_m, chosen, p.point_radius_m, p.area, p.point_min_valid))
        icp_job = pool.submit(timed, "icp_qc", lambda: _icp_qc(reference, aligned, stable, p)) if p.icp_qc else None
        t0 = time.perf_counter()
        px_w, px_h = reference.geometry.pixel_size_m()
        before = normal_difference(reference.height, epoch.height, (px_w, px_h))
        diff = normal_difference(reference.height, aligned.height, (px_w, px_h))
        st_before, st_after = diff_stats(before, stable), diff_stats(diff, stable)
        mask = change_mask(diff, px_w * px_h, stable, params=p.mask)
        changed = mask.mask
        if p.match_dilation_m > 0:  # texture next to a changed region moves with it: search a little wider
            radius = max(1, round(p.match_dilation_m / min(px_w, px_h)))
            yy, xx = np.mgrid[-radius : radius + 1, -radius : radius + 1]
            changed = ndimage.binary_dilation(changed, structure=(xx * xx + yy * yy) <= radius * radius)
        if area is not None:
            changed = changed & area
        timings["mask_s"] = time.perf_counter() - t0
        jobs["relaxation"] = pool.submit(timed, "relaxation", lambda: match_correspondences(ref_m, ep_m, changed,
                                                                                              p.match))
        if p.voxel_icp is not None:
            voxel = p.voxel_icp
            jobs["icp_voxels"] = pool.submit(timed, "icp_voxels",
                                             lambda: _voxel_vectors(reference, aligned, changed, voxel))
        early = pool.submit(after_mask, diff, mask) if after_mask is not None else None
        icp = None
        if icp_job is not None:
            try:
                icp = icp_job.result()
            except IcpError as exc:
                notes.append(f"icp skipped: {exc}")
        if chips is not None:
            done = [job.result() for job in area_parts]
            start = time.perf_counter()
            area_vec = area_vectors(chips, [m for m, _ in done])
            timings["area_s"] = area_s + sum(t for _, t in done) + time.perf_counter() - start  # its threads' sum
        order = [name for name in MATCHERS if name in jobs or (name == "area" and chips is not None)]
        vectors: dict[str, Vectors] = {name: area_vec if name == "area" else jobs[name].result() for name in order}
        if early is not None:
            early.result()
    timings["matchers_s"] = time.perf_counter() - t_match
    t0 = time.perf_counter()
    points = None
    if "virtual_points" in vectors and points_xy is not None:
        points = point_displacements(vectors["virtual_points"], points_xy, p.point_radius_m)
    grid_source = "relaxation"
    if len(vectors["relaxation"]) < p.grid_min_vectors and len(vectors.get("area", vectors["relaxation"])) > len(
            vectors["relaxation"]):
        grid_source = "area"
        notes.append(f"displacement grid from the area matcher: relaxation gave {len(vectors['relaxation'])} "
                     f"vectors < {p.grid_min_vectors}")
    main = vectors[grid_source]
    a, _b, c, _d, e, f = reference.geometry.transform
    rows, cols = reference.height.shape
    rows_increase_y = e > 0
    width_m, height_m = abs(a) * cols, abs(e) * rows
    shape = (max(1, math.ceil(height_m / p.aggregate_cell_m)), max(1, math.ceil(width_m / p.aggregate_cell_m)))
    grid = grid_medians(main.start_m, main.delta_m, c, f, p.aggregate_cell_m, shape,
                        rows_increase_y=rows_increase_y)
    cubic = None
    if len(main) >= 20:
        cubic = fit_cubic_field(main.start_m, main.delta_m)
    else:
        notes.append(f"cubic field (eq. 18) not fitted: {len(main)} vectors < 20")
    area_after = diff_stats(diff, area) if area is not None else None
    timings["aggregate_s"] = time.perf_counter() - t0
    return ChangeResult(aligned=aligned, coreg=coreg, icp=icp, difference_m=diff, stable_before=st_before,
                        stable_after=st_after, area_after=area_after, mask=mask, vectors=vectors, grid=grid,
                        cubic=cubic, notes=notes, points=points, grid_source=grid_source, ortho_check=ortho_check,
                        timings_s=timings)


def change_report(result: ChangeResult) -> dict[str, Any]:
    """JSON-ready statistics of a change result."""
    rep: dict[str, Any] = {
        "stable_before": result.stable_before.as_dict(), "stable_after": result.stable_after.as_dict(),
        "change_mask": {"regions": result.mask.regions, "changed_area_m2": result.mask.changed_area_m2,
                        "sigma_m": result.mask.sigma_m,
                        "threshold_m": float(np.nanmin(result.mask.threshold_m)),
                        "quarter_test_window_cells": result.mask.quarter_window_cells,
                        "region_test": None if result.mask.region_test is None else result.mask.region_test.as_dict()},
        "notes": result.notes, "grid_source": result.grid_source,
    }
    if result.area_after is not None:
        rep["area_of_interest_after"] = result.area_after.as_dict()
    if result.coreg is not None:
        rep["coregistration"] = {**result.coreg.report(), "ortho_check": result.ortho_check}
    if result.icp is not None:
        i = result.icp
        rep["icp_after_coregistration"] = {
            "translation_m": list(i.translation_m), "rotation_deg": list(i.rotation_deg()),
            "rotation_estimated": i.rotation_estimated, "rms_before_m": i.rms_before_m,
            "rms_after_m": i.rms_after_m, "pairs": i.pairs, "sigma_translation_m": list(i.sigma_translation_m)}
    rep["matchers"] = {}
    for name, v in result.vectors.items():
        mag = v.magnitude_m
        rep["matchers"][name] = {"method": v.method, "vectors": len(v), **v.stats,
                                 "median_magnitude_m": float(np.median(mag)) if len(v) else math.nan}
    if result.cubic is not None:
        rep["cubic_field_eq18"] = {"inliers": int(result.cubic.inliers.sum()),
                                   "rms_m": [float(x) for x in result.cubic.rms_m]}
    return rep


@dataclass(frozen=True)
class TrackParams:
    """Settings of virtual-point tracking in the pictures; each value and why."""

    template_half_px: int = 12  # 25 x 25 px: ~10 m of ground at the twin's 0.4 m/px, rigid over a lobe
    search_px: int = 10  # +-10 px: 4 m of slide at 0.4 m/px between the reference and an epoch
    # templates centred on a 5 x 5 grid of ground points 2 m apart on the slope plane around the point (+-4 m:
    # inside a lobe, yet 25 estimates for a median and a spread; ground metres, not pixels, because a grazing
    # view stretches a pixel to a metre or more down the dip)
    spacing_m: float = 2.0
    grid_n: int = 5
    min_rho: float = 0.7  # weaker NCC peaks on natural texture are mostly wrong


def _track_one(earlier: NDArray[np.float32], later: NDArray[np.float32], at_earlier: FloatArray,
               at_later: FloatArray, p: TrackParams) -> FloatArray:
    """Where the template around at_earlier (x, y) of earlier lies in later, searched around at_later."""
    hw, s = p.template_half_px, p.search_px
    size = (2 * hw + 1, 2 * hw + 1)
    tpl = np.asarray(cv2.getRectSubPix(earlier, size, (float(at_earlier[0]), float(at_earlier[1]))), dtype=np.float32)
    if float(tpl.std()) <= 1e-6:
        return np.full(2, np.nan)
    win = cv2.getRectSubPix(later, (2 * (hw + s) + 1, 2 * (hw + s) + 1), (float(at_later[0]), float(at_later[1])))
    rho = cv2.matchTemplate(win, tpl, cv2.TM_CCOEFF_NORMED).astype(np.float64)
    pr, pc = np.unravel_index(int(np.argmax(rho)), rho.shape)
    if rho[pr, pc] < p.min_rho or pr in (0, rho.shape[0] - 1) or pc in (0, rho.shape[1] - 1):
        return np.full(2, np.nan)
    sc, sr = subpixel_peak(rho, int(pr), int(pc))
    c2, r2, _ = refine_translation(tpl, later, float(at_later[0]) + sc - s, float(at_later[1]) + sr - s)
    return np.array([c2, r2])


def _intersect(cams: Sequence[Camera], uv: Sequence[FloatArray]) -> FloatArray:
    """World points (N, 3) where the rays through uv (N, 2) of each camera meet (least squares)."""
    return intersect_rays(np.stack([cam.pose.centre_m for cam in cams]),
                          np.stack([cam.rays(pix) for cam, pix in zip(cams, uv, strict=True)]))


def track_points(earlier: Mapping[str, NDArray[np.float32]], later: Mapping[str, NDArray[np.float32]],
                 cams_earlier: Mapping[str, Camera], cams_later: Mapping[str, Camera], points_m: FloatArray,
                 params: TrackParams | None = None, normal: FloatArray | None = None) -> list[PointDisplacement]:
    """World displacement of each point by NCC tracking in every camera's pictures and re-triangulation.

    Templates at the projections of ground points around the point (a grid on the plane with the given
    normal, world up by default) are found in the epoch's pictures (NCC peak, Lucas-Kanade refinement:
    `similarity`); each template's image motion, applied at the point's own projection in every camera, is
    intersected again (least-squares rays). Median and NMAD of these displacements give the value and sigma.
    No surface grid is involved, so a slide along its own surface is measured at the pictures' resolution.
    """
    p = params or TrackParams()
    keys = [k for k in cams_earlier if k in cams_later and k in earlier and k in later]
    if len(keys) < 2:
        raise ValueError("tracking needs the pictures of at least two cameras in both epochs")
    n_up = np.array([0.0, 0.0, 1.0]) if normal is None else np.asarray(normal, dtype=np.float64)
    n_up = n_up / np.linalg.norm(n_up)
    a1 = np.cross(n_up, [1.0, 0.0, 0.0] if abs(n_up[0]) < 0.9 else [0.0, 1.0, 0.0])
    a1 /= np.linalg.norm(a1)
    a2 = np.cross(n_up, a1)
    steps = (np.arange(p.grid_n) - (p.grid_n - 1) / 2) * p.spacing_m
    offsets = np.array([i * a1 + j * a2 for j in steps for i in steps])
    out: list[PointDisplacement] = []
    nan3 = (math.nan, math.nan, math.nan)
    for xyz in np.asarray(points_m, dtype=np.float64).reshape(-1, 3):
        before, after = [], []
        for k in keys:
            at, at_later = cams_earlier[k].project(xyz[None])[0], cams_later[k].project(xyz[None])[0]
            u0, u0_later = cams_earlier[k].project(xyz + offsets), cams_later[k].project(xyz + offsets)
            found = np.array([_track_one(earlier[k], later[k], a, b, p) for a, b in zip(u0, u0_later, strict=True)])
            # each template's image motion applied at the point itself: the two cameras' rays then pass through
            # one ground point (templates at equal pixel offsets see different ground in the two cameras, and
            # intersecting those skew rays before and after a move does not return the move)
            before.append(np.repeat(at[None], len(offsets), axis=0))
            after.append(found - (u0_later - at_later))
        x0 = _intersect([cams_earlier[k] for k in keys], before)
        x1 = _intersect([cams_later[k] for k in keys], after)
        d = x1 - x0
        d = d[np.all(np.isfinite(d), axis=1)]
        if len(d) < 3:
            out.append(PointDisplacement(nan3, math.nan, nan3, len(d)))
            continue
        med = np.median(d, axis=0)
        sig = MEDIAN_SE * NMAD_SCALE * np.median(np.abs(d - med), axis=0) / math.sqrt(len(d))
        out.append(PointDisplacement((float(med[0]), float(med[1]), float(med[2])), float(np.linalg.norm(med)),
                                     (float(sig[0]), float(sig[1]), float(sig[2])), len(d)))
    return out
