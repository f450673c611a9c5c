"""One epoch against the reference: co-register on stable ground, difference, change mask, vectors, grids.

Pure: both epochs come in as `EpochGrid`s on one grid (the command resamples and does the I/O).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage

from server.pipeline.aggregate import CubicField, DisplacementGrid, fit_cubic_field, grid_medians
from server.pipeline.area_correlation import AreaCorrelationParams, area_correlation
from server.pipeline.change_mask import ChangeMask, ChangeMaskParams, change_mask
from server.pipeline.coregister import CoregistrationResult, coregister_dem
from server.pipeline.correspond import EpochGrid, MatchParams, Vectors, match_correspondences
from server.pipeline.dem_difference import DiffStats, diff_stats, normal_difference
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
)
from server.pipeline.nuth_kaab import NuthKaabParams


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
    point_radius_m: float = 2.0  # virtual points: vectors within 2 m (one 2 x 2 m cell's reach)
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


def _shift_epoch(epoch: EpochGrid, coreg: CoregistrationResult) -> EpochGrid:
    ortho = shift_bilinear(epoch.ortho, coreg.fit.x_px, coreg.fit.y_px)
    return EpochGrid(height=coreg.aligned, ortho=ortho, geometry=epoch.geometry)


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
    return Vectors(start_m=start, end_m=end, quality=rms, probability=np.ones(len(rms)),
                   residual_m=rms, method="voxel_icp_seed001", stats={"voxels": float(len(rms))})


def point_vectors(reference: EpochGrid, aligned: EpochGrid, points_xy: FloatArray, radius_m: float,
                  params: AreaCorrelationParams | None = None) -> Vectors:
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
                                     "min_rho": min(p.min_rho, 0.5)})
    return area_correlation(reference, aligned, region, dense)


def measure_change(reference: EpochGrid, epoch: EpochGrid, stable: BoolArray, area: BoolArray | None = None,
                   params: ChangeParams | None = None, points_xy: FloatArray | None = None) -> ChangeResult:
    """Compare epoch with reference (same grid); stable cells drive co-registration and sigma."""
    p = params or ChangeParams()
    if reference.height.shape != epoch.height.shape:
        raise ValueError("reference and epoch must be on one grid")
    notes: list[str] = []
    ok = np.isfinite(reference.height) & np.isfinite(epoch.height)
    if not (stable & ok).any():
        raise ValueError("no stable area left where both surface models have data")
    coreg = None
    aligned = epoch
    if p.coregister:
        coreg = coregister_dem(reference.height, epoch.height, reference.geometry, stable, p.nuth_kaab)
        aligned = _shift_epoch(epoch, coreg)
    icp = None
    if p.icp_qc:
        try:
            icp = _icp_qc(reference, aligned, stable, p)
        except IcpError as exc:
            notes.append(f"icp skipped: {exc}")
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
    vectors: dict[str, Vectors] = {"relaxation": match_correspondences(reference, aligned, changed, p.match)}
    if p.area is not None:
        vectors["area"] = area_correlation(reference, aligned, changed, p.area)
    if p.voxel_icp is not None:
        vectors["icp_voxels"] = _voxel_vectors(reference, aligned, changed, p.voxel_icp)
    if points_xy is not None and len(points_xy):
        vectors["virtual_points"] = point_vectors(reference, aligned, points_xy, p.point_radius_m, p.area)
    main = vectors["relaxation"]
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
    return ChangeResult(aligned=aligned, coreg=coreg, icp=icp, difference_m=diff, stable_before=st_before,
                        stable_after=st_after, area_after=area_after, mask=mask, vectors=vectors, grid=grid,
                        cubic=cubic, notes=notes)


def change_report(result: ChangeResult) -> dict[str, Any]:
    """JSON-ready statistics of a change result."""
    rep: dict[str, Any] = {
        "stable_before": result.stable_before.as_dict(), "stable_after": result.stable_after.as_dict(),
        "change_mask": {"regions": result.mask.regions, "changed_area_m2": result.mask.changed_area_m2,
                        "sigma_m": result.mask.sigma_m,
                        "threshold_m": float(np.nanmin(result.mask.threshold_m))},
        "notes": result.notes,
    }
    if result.area_after is not None:
        rep["area_of_interest_after"] = result.area_after.as_dict()
    if result.coreg is not None:
        rep["coregistration"] = result.coreg.report()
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
