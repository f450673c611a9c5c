"""One epoch's surface from a stereo pair: rectify, match (guided band), triangulate, grid (DESIGN steps 3-6).

Pure: images, cameras and an optional reference in; point cloud, grids, QC and timings out. Matching runs in
horizontal strips (SurfaceParams.strip_threads of them matched and refined at a time, each triangulated once
matched) so that memory stays bounded at 21 MP. The search band per pixel comes from the reference surface
when one is given (its grid projected into the rectified left image), else from a coarse pass at reduced
resolution over the site's depth range (coarse-to-fine), so that the full-resolution search is always a
narrow band; a depth range that spans at most SurfaceParams.coarse_max_range_px of disparity (a close-range
pair) is searched whole at full resolution instead.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from server.pipeline.feature_band import feature_disparities, interpolate_disparity
from server.pipeline.match import Disparity, MatchParams, MatchQC, fill_rows_linear, match_pair
from server.pipeline.orthoimage import footprint_blur, projected_ortho
from server.pipeline.rectify import Rectification, original_to_rectified, rectify_pair, remap_image, valid_mask
from server.pipeline.slope_frame import fit_slope_frame
from server.pipeline.surface import NEIGHBOUR_WEIGHT, GridSpec, SurfaceGrid, map_view_surface, slope_surface
from server.pipeline.triangulate import PointCloud, predicted_disparity, triangulate
from shared.geometry.camera import Camera
from shared.geometry.slope_frame import SlopeFrame

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]
Array = NDArray[np.float64]


LEVEL_ROI_HALO_PX = 8  # pyramid pixels matched around the roi at each level, so its filters see real matches


class SurfaceInputError(ValueError):
    """The pair cannot give a surface (no overlap, blank images, reference of another place)."""


@dataclass(frozen=True)
class SurfaceParams:
    """Settings of the epoch surface stage."""

    match: MatchParams = field(default_factory=MatchParams)
    grid_step_px: int = 1  # a point at every pixel of interest (seed 002 step 4 used a 2 px grid)
    strip_rows: int = 1024
    strip_overlap_rows: int = 32
    strip_threads: int = 2  # strips matched at a time (1: one after the other; the same result either way)
    coarse_max_range_px: float = 160.0
    level_margin_px: float = 7.0  # band half-width at each finer pyramid level (7 px -> 16 SGBM disparities)
    # pyramid levels refined by least squares, holes interpolated along the rows (fill_rows_linear), 5 px
    # median; False: SGBM levels, holes filled from the farther side along the row (fill_background) and
    # median. Full-res twin: the full-res prediction's median error 1.00 -> 0.69 px, beyond the 7 px band
    # 1.9 -> 0.6 % of the pixels (19 -> 5 % where matching failed); visible area covered 0.941 -> 0.959,
    # points at gross error (> 1 m) 0.154 -> 0.125 %. A Gaussian fill across holes did as well on the twin
    # but bent a plane's disparity inside large holes (4.8 px off in a test).
    coarse_refine: bool = True
    margin_px: float | None = None  # band half-width at full resolution; None: from the coarse scale
    reference_margin_m: float = 2.0  # expected change since the reference (the band must contain it)
    cell_m: float | None = None  # None: 4 ground pixels (twice the seed's 2 px spacing) or 2 x a coarser step
    map_cell_m: float | None = None
    cell_height: str = "plane"  # "plane": robust plane at the cell centre (surface.py); "median" of the points
    cell_neighbour_weight: float = NEIGHBOUR_WEIGHT  # the plane's weight of neighbouring cells' points (surface.py)
    min_texture: float = 2.0  # grey-level standard deviation below which an image is blank or fogged
    min_measured_fraction: float = 0.05
    max_median_sigma_px: float = 0.2  # clear twin and synthetic pairs: 0.03-0.09 px; fog: 0.25 px
    seed: int = 0
    rectify_frame: str = "centre"  # "centre": the left image's size; "fit": both whole footprints (convergent)
    band: str = "pyramid"  # without a reference: "pyramid" (coarse-to-fine) or "features" (affine-SIFT ties)
    feature_margin_px: float = 7.0  # band half-width around the interpolated tie-point disparities
    min_feature_matches: int = 30


@dataclass(frozen=True)
class ReferenceSurface:
    """A reference surface model: its slope frame and grid (from an earlier epoch's products)."""

    frame: SlopeFrame
    grid: SurfaceGrid


@dataclass(frozen=True)
class EpochSurface:
    """Products and QC of one epoch."""

    rect: Rectification
    cloud: PointCloud
    slope_grid: SurfaceGrid
    map_grid: SurfaceGrid
    frame: SlopeFrame
    qc: dict[str, Any]
    timings_s: dict[str, float]


def _texture(img: U8) -> float:
    g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
    small = cv2.resize(g, (max(1, g.shape[1] // 8), max(1, g.shape[0] // 8)), interpolation=cv2.INTER_AREA)
    lap = cv2.Laplacian(np.asarray(small, np.float32), cv2.CV_32F)
    return float(np.std(np.asarray(lap)))


def _filled_band(pred: F32) -> F32:
    """A predicted disparity with its holes interpolated along the rows and a 5 px median over its steps."""
    return np.asarray(cv2.medianBlur(fill_rows_linear(pred), 5), np.float32)


def _band_from_coarse(left: U8, right: U8, d_lo: float, d_hi: float, p: SurfaceParams,
                      roi: NDArray[np.bool_] | None = None) -> tuple[F32 | None, float]:
    """Predicted full-resolution disparity from a pyramid (factor 4 per level) and the margin to use.

    The coarsest level, chosen so that the whole range spans at most coarse_max_range_px, searches it all;
    every finer level searches +- level_margin_px around the level above (16 SGBM disparities). With
    coarse_refine each level is refined to sub-pixel precision and its holes are interpolated across: a
    level's error grows four-fold at the next, and a prediction off by more than the band, or with steps that
    are not in the ground, leaves the residual search nothing to find. A range that spans at most
    coarse_max_range_px at full resolution needs no pyramid: (None, 0) and the whole range is searched there
    (a close-range pair, Middlebury Motorcycle at 1:5: within 1 px of the truth on 79.7 % of its pixels
    against 75.5 % before #29.8, through a level at quarter size that loses the thin parts; plain SGBM 78.4 %).
    """
    span = max(d_hi - d_lo, 1.0)
    levels = 0
    while span / 4.0 ** levels > p.coarse_max_range_px and levels < 6:
        levels += 1
    if levels == 0:
        return None, 0.0
    h, w = left.shape[:2]
    pred: F32 | None = None
    prev_sx = 1.0
    for k in range(levels, 0, -1):
        size = (max(16, round(w / 4.0 ** k)), max(16, round(h / 4.0 ** k)))
        sx = size[0] / w
        ls = np.asarray(cv2.resize(left, size, interpolation=cv2.INTER_AREA), np.uint8)
        rs = np.asarray(cv2.resize(right, size, interpolation=cv2.INTER_AREA), np.uint8)
        level_params = replace(p.match, refine=p.coarse_refine, fill_holes=not p.coarse_refine)
        lo, hi = math.floor(d_lo * sx) - 1, math.ceil(d_hi * sx) + 1
        level_roi = None if roi is None else _level_roi(roi, size)
        if pred is None:
            res = match_pair(ls, rs, lo, hi, level_params, roi=level_roi)
        else:
            guess = np.asarray(cv2.resize(pred, size, interpolation=cv2.INTER_LINEAR), np.float32) * (sx / prev_sx)
            res = match_pair(ls, rs, lo, hi, level_params, predicted_px=guess, margin_px=p.level_margin_px,
                             roi=level_roi)
        pred = res.disparity_px
        if p.coarse_refine:
            pred = _filled_band(pred)
        prev_sx = sx
    assert pred is not None
    full = np.asarray(cv2.resize(pred, (w, h), interpolation=cv2.INTER_LINEAR), np.float32) / prev_sx
    margin = p.margin_px if p.margin_px is not None else p.level_margin_px
    return full, margin


def _level_roi(roi: NDArray[np.bool_], size: tuple[int, int]) -> NDArray[np.bool_]:
    """The roi at a pyramid level's size (width, height), grown by LEVEL_ROI_HALO_PX there."""
    small = np.asarray(cv2.resize(roi.astype(np.uint8), size, interpolation=cv2.INTER_AREA) > 0, np.uint8)
    k = 2 * LEVEL_ROI_HALO_PX + 1
    return np.asarray(cv2.dilate(small, np.ones((k, k), np.uint8)), bool)


def _band_from_features(rect: Rectification, left: U8, right: U8, d_lo: float, d_hi: float,
                        roi: NDArray[np.bool_] | None, p: SurfaceParams) -> tuple[F32, float, int]:
    """Predicted disparity interpolated between affine-SIFT tie points (original images), the margin, the count."""
    pts, disp = feature_disparities(rect, left, right, d_lo, d_hi, roi)
    if len(disp) < p.min_feature_matches:
        raise SurfaceInputError(f"only {len(disp)} feature matches between the rectified images (at least "
                                f"{p.min_feature_matches} needed): the images do not overlap, the calibration or "
                                "orientation is wrong or the scene is hidden")
    pred = interpolate_disparity(pts, disp, (rect.height_px, rect.width_px))
    margin = p.margin_px if p.margin_px is not None else p.feature_margin_px
    return pred, margin, len(disp)


def _band_from_reference(rect: Rectification, ref: ReferenceSurface, p: SurfaceParams) -> tuple[F32, float]:
    """Predicted disparity of the reference surface in the rectified left image (NaN where it is unseen)."""
    xyz, valid = ref.grid.cell_centres_world()
    col, row, d = predicted_disparity(rect, xyz[valid])
    h, w = rect.height_px, rect.width_px
    block = 8
    hb, wb = math.ceil(h / block), math.ceil(w / block)
    ci, ri = np.floor(col / block).astype(np.int64), np.floor(row / block).astype(np.int64)
    ok = np.isfinite(d) & (ci >= 0) & (ci < wb) & (ri >= 0) & (ri < hb)
    coarse = np.full(hb * wb, -np.inf, np.float32)
    np.maximum.at(coarse, ri[ok] * wb + ci[ok], d[ok].astype(np.float32))  # nearest surface wins
    grid = np.where(np.isfinite(coarse), coarse, np.nan).reshape(hb, wb).astype(np.float32)
    if not np.isfinite(grid).any():
        raise SurfaceInputError("the reference surface does not project into the left image: "
                                "is it a reference of another site or camera setup?")
    filled = _filled_band(grid)  # the farther side's value before
    pred = np.asarray(cv2.resize(filled, (wb * block, hb * block), interpolation=cv2.INTER_LINEAR),
                      np.float32)[:h, :w]
    z_med = float(np.nanmedian(rect.focal_px * rect.baseline_m / np.maximum(d[ok] - rect.doffs_px, 1e-6)))
    margin_from_motion = rect.focal_px * rect.baseline_m / (z_med * z_med) * p.reference_margin_m
    margin = p.margin_px if p.margin_px is not None else max(4.0, margin_from_motion + 2.0)
    return pred, margin


def _aoi_mask(rect: Rectification, polygons_px: list[Array]) -> NDArray[np.bool_] | None:
    """Rasterise area-of-interest polygons (original left pixels) in the rectified left image."""
    if not polygons_px:
        return None
    mask = np.zeros((rect.height_px, rect.width_px), np.uint8)
    for poly in polygons_px:
        dense = []
        for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
            t = np.linspace(0.0, 1.0, 32, endpoint=False)[:, None]
            dense.append(a + t * (b - a))
        pts = original_to_rectified(rect, "left", np.concatenate(dense))
        cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], 1)
    return mask.astype(bool)


def _depth_outside_range(rect: Rectification, rl: U8, rr: U8, depth_range_m: tuple[float, float],
                         p: SurfaceParams, roi: NDArray[np.bool_] | None) -> str | None:
    """Why nothing matched when the scene lies outside the depth range: a wide coarse search finds it elsewhere.

    One plain SGBM pass at about 480 px width over every disparity from infinity to half the image width;
    when it matches a fair part of the overlap at a median depth outside the range searched, that range is
    the likely cause (None otherwise, and then the calibration or the pictures are).
    """
    h, w = rl.shape[:2]
    sx = min(1.0, 480.0 / w)
    size = (max(16, round(w * sx)), max(16, round(h * sx)))
    ls = np.asarray(cv2.resize(rl, size, interpolation=cv2.INTER_AREA), np.uint8)
    rs = np.asarray(cv2.resize(rr, size, interpolation=cv2.INTER_AREA), np.uint8)
    lo, hi = math.floor(rect.doffs_px * sx) - 1, math.ceil((rect.doffs_px + 0.5 * w) * sx) + 1
    res = match_pair(ls, rs, lo, hi, replace(p.match, refine=False, fill_holes=False),
                     roi=None if roi is None else _level_roi(roi, size))
    seen = np.asarray(cv2.resize(valid_mask(rect, "left").astype(np.uint8), size,
                                 interpolation=cv2.INTER_NEAREST), bool)
    ok = res.measured & seen
    if ok.sum() < 0.2 * max(int(seen.sum()), 1):
        return None
    parallax = float(np.median(res.disparity_px[ok])) / sx - rect.doffs_px
    near, far = depth_range_m
    if parallax <= 0.0:
        where = "beyond any finite depth"
    else:
        depth = rect.focal_px * rect.baseline_m / parallax
        if 0.9 * near <= depth <= 1.1 * far:
            return None
        where = f"at a median depth of {depth:.4g} m"
    return (f"a wide search over every depth matched {100 * ok.sum() / seen.sum():.0f}% of the overlap {where}, "
            f"outside the depth range {near:g}-{far:g} m searched: the depth range (site.toml depth_range_m) is "
            "the likely cause, not the calibration")


def surface_from_pair(left_img: U8, right_img: U8, left: Camera, right: Camera, depth_range_m: tuple[float, float],
                      params: SurfaceParams = SurfaceParams(), reference: ReferenceSurface | None = None,
                      aoi_polygons_px: list[Array] | None = None,
                      on_cloud: Callable[[PointCloud], None] | None = None) -> EpochSurface:
    """All the stages for one epoch (original, distorted images; cameras with corrected orientations).

    on_cloud (optional) is called with the point cloud as soon as it has passed the QC tests, before the
    grids are made: the caller may start writing it meanwhile (it must not change it).
    """
    timings: dict[str, float] = {}
    for name, img, cam in (("left", left_img, left), ("right", right_img, right)):
        if img.shape[:2] != (cam.model.height_px, cam.model.width_px):
            raise SurfaceInputError(f"{name} image is {img.shape[1]}x{img.shape[0]} px but its calibration says "
                                    f"{cam.model.width_px}x{cam.model.height_px} px")
        if _texture(img) < params.min_texture:
            raise SurfaceInputError(f"{name} image has no texture to match (blank, fogged, snow or night)")
    t0 = time.perf_counter()
    rect = rectify_pair(left, right, frame=params.rectify_frame)
    rl = remap_image(left_img, rect.map_left)
    rr = remap_image(right_img, rect.map_right)
    inside = valid_mask(rect, "left")
    timings["rectify_s"] = time.perf_counter() - t0

    aoi = _aoi_mask(rect, aoi_polygons_px or [])
    keep_mask = inside if aoi is None else inside & aoi
    # matched pixels: the points to keep and a margin for the neighbourhood filters (nothing far outside)
    roi = None if aoi is None else cv2.dilate(keep_mask.astype(np.uint8), np.ones((33, 33), np.uint8)) > 0

    t0 = time.perf_counter()
    near, far = depth_range_m
    d_hi = rect.disparity_for_depth(near * 0.95)
    d_lo = rect.disparity_for_depth(far * 1.05)
    n_features: int | None = None
    pred: F32 | None
    if reference is not None:
        pred, margin = _band_from_reference(rect, reference, params)
    elif params.band == "features":
        pred, margin, n_features = _band_from_features(rect, left_img, right_img, d_lo, d_hi, roi, params)
    elif params.band == "pyramid":
        pred, margin = _band_from_coarse(rl, rr, d_lo, d_hi, params, roi)
    else:
        raise ValueError(f"band '{params.band}': expected 'pyramid' or 'features'")
    timings["band_s"] = time.perf_counter() - t0
    direct = pred is None  # the whole range searched at full resolution (a narrow one)

    if params.grid_step_px > 1:
        on_grid = np.zeros_like(keep_mask)
        on_grid[::params.grid_step_px, ::params.grid_step_px] = True
        keep_mask &= on_grid
    t0 = time.perf_counter()
    h = rect.height_px
    qcs: list[MatchQC] = []
    kept_sigma: list[F32] = []  # precision of the pixels that become points (the area of interest)
    # two strips are matched at a time (each in its own thread; the matcher's single-threaded numpy parts leave
    # a core free, which the other strip's SGBM or refinement takes), and each strip is triangulated in a third
    # thread once matched; strips are independent, so the result is the same as one after the other
    strips = []
    for s0 in range(0, h, params.strip_rows):
        s1 = min(h, s0 + params.strip_rows)
        strips.append((s0, s1, max(0, s0 - params.strip_overlap_rows), min(h, s1 + params.strip_overlap_rows)))

    def match_strip(a0: int, a1: int, band: F32 | None) -> Disparity:
        return match_pair(rl[a0:a1], rr[a0:a1], d_lo, d_hi, params.match,
                          predicted_px=None if band is None else np.ascontiguousarray(band[a0:a1]),
                          margin_px=margin, roi=None if roi is None else roi[a0:a1])

    with ThreadPoolExecutor(max_workers=max(1, params.strip_threads)) as match_pool, \
            ThreadPoolExecutor(max_workers=1) as tri_pool:
        matching = [match_pool.submit(match_strip, a0, a1, pred) for _, _, a0, a1 in strips]
        jobs: list[Future[PointCloud]] = []
        for (s0, s1, a0, _), job in zip(strips, matching, strict=True):
            res = job.result()
            qcs.append(res.qc)
            core = slice(s0 - a0, s1 - a0)
            kept_sigma.append(res.sigma_px[core][res.measured[core] & keep_mask[s0:s1]])
            disp = np.where(res.measured[core], res.disparity_px[core], np.nan).astype(np.float32)
            jobs.append(tri_pool.submit(triangulate, rect, disp, res.sigma_px[core], rl, keep_mask, 1e-3, s0))
            del res, job
        matching.clear()
        timings["match_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        clouds = [j.result() for j in jobs]
    cloud = PointCloud(np.concatenate([c.xyz_m for c in clouds]), np.concatenate([c.rgb for c in clouds]),
                       np.concatenate([c.sigma_m for c in clouds]), np.concatenate([c.pixel_rc for c in clouds]))
    timings["triangulate_s"] = time.perf_counter() - t1  # what is left after matching
    del clouds, jobs, pred  # strips and the band: ~1 GB at 21 MP that the grids can use
    measured = len(cloud) / max(int(keep_mask.sum()), 1)
    n_pix = sum(q.pixels for q in qcs)

    def frac(attr: str) -> float:
        return float(sum(getattr(q, attr) * q.pixels for q in qcs) / max(n_pix, 1))

    if measured < params.min_measured_fraction:
        lead = (f"only {100 * measured:.1f}% of the overlap matched (left-right check rejected "
                f"{100 * frac('lr_rejected_fraction'):.1f}%, the neighbour and island tests "
                f"{100 * frac('discontinuity_rejected_fraction'):.1f}%)")
        hint = None if reference is not None else _depth_outside_range(rect, rl, rr, depth_range_m, params, roi)
        raise SurfaceInputError(f"{lead}: {hint}" if hint else
                                f"{lead}: the images do not overlap, the calibration or orientation is wrong, the "
                                "scene is hidden, or the two views differ too much for window matching")
    # judged where points are kept: outside the area of interest (sky, foreground, ground the reference
    # surface does not cover) the band is a guess and its matches are discarded anyway
    sigma_kept = np.concatenate(kept_sigma) if kept_sigma else np.empty(0, np.float32)
    median_sigma_px = (float(np.nanmedian(sigma_kept)) if np.isfinite(sigma_kept).any()
                       else float(np.nanmedian([q.median_sigma_px for q in qcs])))
    if not median_sigma_px <= params.max_median_sigma_px:
        raise SurfaceInputError(f"median matching precision {median_sigma_px:.2f} px exceeds "
                                f"{params.max_median_sigma_px} px: low contrast (fog, snow, haze, blur), or "
                                "pictures that do not show the same ground")
    if on_cloud is not None:
        on_cloud(cloud)

    t0 = time.perf_counter()
    frame = reference.frame if reference is not None else fit_slope_frame(cloud.xyz_m, rng=params.seed)
    depth = (cloud.xyz_m[::16] - left.pose.centre_m) @ rect.r_cw_rect[:, 2]  # every 16th point is plenty
    ground_px = float(np.median(depth)) / rect.focal_px
    # default: four ground pixels (16 points a cell), or twice a coarser point spacing
    cell = params.cell_m if params.cell_m is not None else 2.0 * ground_px * max(2, params.grid_step_px)
    spec: GridSpec | None = None
    if reference is not None and (params.cell_m is None or math.isclose(reference.grid.spec.cell_m, cell)):
        spec = reference.grid.spec  # the same cells as the reference, so that models difference cell by cell
        cell = spec.cell_m
    # the two grids are independent and their sorts release the GIL: one thread each
    with ThreadPoolExecutor(max_workers=2) as pool:
        slope_job = pool.submit(slope_surface, cloud.xyz_m, cloud.sigma_m, None, frame, cell, spec,
                                params.cell_height, params.cell_neighbour_weight)
        map_job = pool.submit(map_view_surface, cloud.xyz_m, cloud.sigma_m, None, params.map_cell_m or cell,
                              params.cell_height, params.cell_neighbour_weight)
        slope_grid, map_grid = slope_job.result(), map_job.result()
    # orthoimages sampled in the picture at the cell centres (orthoimage.py), not the points' mean colours
    blurred = footprint_blur(rl, cell / ground_px)
    slope_grid = replace(slope_grid, ortho_rgb=projected_ortho(slope_grid, rect, blurred))
    if map_grid.spec.cell_m != cell:
        blurred = footprint_blur(rl, map_grid.spec.cell_m / ground_px)
    map_grid = replace(map_grid, ortho_rgb=projected_ortho(map_grid, rect, blurred))
    timings["grid_s"] = time.perf_counter() - t0

    qc: dict[str, Any] = {
        "points": len(cloud),
        "measured_fraction_of_overlap": measured,
        "overlap_pixels": int(keep_mask.sum()),
        "lr_rejected_fraction": frac("lr_rejected_fraction"),
        "discontinuity_rejected_fraction": frac("discontinuity_rejected_fraction"),
        "band_rejected_fraction": frac("band_rejected_fraction"),
        "occlusion_rejected_fraction": frac("occlusion_rejected_fraction"),
        "median_sigma_px": median_sigma_px,
        "median_point_precision_m": float(np.median(cloud.sigma_m)),
        "band": ("reference" if reference is not None else "features" if n_features is not None
                 else "full-range" if direct else "coarse-to-fine"),
        "feature_matches": n_features,
        "rectified_size_px": [rect.width_px, rect.height_px],
        "band_margin_px": margin,
        "disparity_range_px": [d_lo, d_hi],
        "disparity_evaluations": sum(q.disparity_evaluations for q in qcs),
        "cell_m": cell,
        "cell_height": params.cell_height,
        "cell_neighbour_weight": params.cell_neighbour_weight if params.cell_height == "plane" else 0.0,
        "lsm_window_px": params.match.subpixel.window_px,
        "lsm_prefilter_px": params.match.subpixel.prefilter_sigma_px,
        "lsm_iterations": max((q.lsm_iterations for q in qcs), default=0),
        "lsm_final_step_px": max((q.lsm_final_step_px for q in qcs), default=0.0),
        "lsm_step_tol_px": params.match.subpixel.step_tol_px,
        "island_min_px": params.match.segment_min_px or 0,
        "ground_pixel_m": ground_px,
        "slope_grid_coverage": slope_grid.coverage,
        "slope_inclination_deg": frame.inclination_deg,
        "baseline_m": rect.baseline_m,
    }
    return EpochSurface(rect, cloud, slope_grid, map_grid, frame, qc, timings)
