"""Which rectified left pixels of a twin pair see ground that the right camera sees too (from the truth).

A pixel whose true surface point is hidden from the right camera (behind a ridge or a boulder) or lies
outside the right image cannot be matched; issue #5's coverage target counts the visible area only.

Method (exact rays on the truth surface, the twin's own ray tracer shared.twin.raytrace):
  1. The truth is the epoch-0 reference height grid along the slope-frame Ze (truth/000.npz, 0.5 m cells,
     bilinear; the surface the twin rendered and that depth_errors() in surface_twin.py measures against).
  2. The pixel's true surface point P is the first hit of its rectified left ray (pixel centre) with that
     surface: a march safe against skipping ridges (local slope and height bounds), then a bracketed
     Newton (|height residual| < 0.5 mm). A hit counts as decided when P lies on the surface within 1 cm.
  3. P is projected into the rectified right image (same row, col - disparity) and the right ray through
     it is traced the same way. P is visible from both cameras when the right ray's first hit is P itself:
     range >= |P - C_right| - RANGE_TOL_M, and the right pixel lies inside the right image's valid area.
     RANGE_TOL_M = 5 cm: both hits are exact to ~1 cm along the ray (residual 0.5 mm over a slope of the
     height along the ray clamped at >= 0.05), so anything more than 5 cm in front of P along the right ray
     is real ground; there is no sampling, z-buffer or depth-spread tolerance to tune.
  4. Decisions are made on blocks of b x b pixels (the ray of the block centre), b the smallest with at
     most MAX_CELLS blocks touching the keep mask: b = 1 (every pixel) at quarter scale, 4 at full scale
     (~0.3 m on the ground, the size of a quarter-scale pixel), so the cost stays ~1-2 s at any scale.
     A ray whose Newton stalls at a kink of the bilinear surface (~0.1 %) is retried through other points
     of its block; blocks still undecided count as visible, which can only lower visible coverage.
     sampled_fraction is the decided share of the keep pixels and should be ~1.
A z-buffer of dense surface samples projected into both views (tried first) agreed with these rays on
98 % of the pixels at quarter scale but, deciding per pixel area, missed occlusions thinner than a pixel
and needed a depth tolerance that grows with obliquity; it was no faster.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server.pipeline.rectify import Rectification, valid_mask
from shared.errors import FormatError
from shared.geometry.slope_frame import SlopeFrame
from shared.twin.api import load_truth
from shared.twin.fields import GridField
from shared.twin.raytrace import Surface, intersect_pixels

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]

MAX_CELLS = 600_000  # decision blocks (ray pairs) at most
CHUNK_RAYS = 100_000
RANGE_TOL_M = 0.05  # the right ray's first hit may be this much nearer than P and still be P
HIT_TOL_M = 0.01  # a hit lies on the surface within this (height residual along Ze)


@dataclass(frozen=True)
class Visibility:
    """Keep pixels whose true ground both cameras see, and the figures of the decision."""

    visible: Mask  # (H, W), within the keep mask
    stats: dict[str, Any]
    ground_world_m: Array | None = None  # (n, 3) true ground of each visible, decided block's centre ray


def reference_surface(twin: Path, epoch: int = 0) -> tuple[GridField, SlopeFrame]:
    """The reference height grid along Ze of an epoch's truth and its slope frame.

    Reads only the three arrays needed (all of them take ~1.4 s to decompress).
    """
    arrays, doc = load_truth(twin, epoch, names=("u_m", "v_m", "reference_w_m"))
    u, v, w = arrays["u_m"], arrays["v_m"], arrays["reference_w_m"]
    cell = float(u[1] - u[0])
    if not (np.allclose(np.diff(u), cell) and np.allclose(np.diff(v), cell)):
        raise FormatError(str(Path(twin) / "truth" / f"{epoch:03d}.npz"), "u_m/v_m", "the truth grid is not regular")
    sf = doc["slope_frame"]
    frame = SlopeFrame(np.array(sf["origin_world_m"], float), np.array(sf["axes_rows_world"], float))
    return GridField(float(u[0]), float(v[0]), cell, np.ascontiguousarray(w, np.float32)), frame


def _blocks(keep: Mask, b: int) -> Mask:
    """Blocks of b x b pixels holding a keep pixel."""
    h, w = keep.shape
    pad = np.zeros((-(-h // b) * b, -(-w // b) * b), bool)
    pad[:h, :w] = keep
    return np.asarray(pad.reshape(pad.shape[0] // b, b, pad.shape[1] // b, b).any(axis=(1, 3)), bool)


def _on_surface(grid: GridField, s: NDArray[np.float32]) -> Mask:
    """Points (N, 3, slope frame) lying on the surface within HIT_TOL_M."""
    ok = np.asarray(np.all(np.isfinite(s), axis=1), bool)
    res = np.full(len(s), np.inf, np.float32)
    res[ok] = np.abs(s[ok, 2] - grid.sample(s[ok, 0], s[ok, 1]))
    hit: Mask = ok & (res < HIT_TOL_M)
    return hit


@dataclass(frozen=True)
class _Pair:
    """The rectified pair's rays, cameras and truth surface."""

    rect: Rectification
    grid: GridField
    surface: Surface
    frame: SlopeFrame
    right_valid: Mask

    def decide(self, cols: NDArray[np.float32],
               rows: NDArray[np.float32]) -> tuple[Mask, Mask, Mask, NDArray[np.float32]]:
        """For rectified left pixels: decided (both hits found), seen by the right camera, inside its view, hit."""
        rect, frame, grid = self.rect, self.frame, self.grid
        h, w = self.right_valid.shape
        cam_l, cam_r = rect.rect_camera("left"), rect.rect_camera("right")
        c_r = frame.to_slope(cam_r.pose.centre_m)
        hit_l = intersect_pixels(cam_l, frame.axes, frame.to_slope(cam_l.pose.centre_m), self.surface, cols, rows)
        s = hit_l.point_slope
        ok_l = _on_surface(grid, s)
        # rectified left camera frame
        p = (s.astype(np.float64) @ (frame.axes @ rect.r_cw_rect)
             + (frame.origin_m - cam_l.pose.centre_m) @ rect.r_cw_rect)
        with np.errstate(divide="ignore", invalid="ignore"):
            col_r = rect.focal_px * (p[:, 0] - rect.baseline_m) / p[:, 2] + rect.cx_right_px
            row = rect.focal_px * p[:, 1] / p[:, 2] + rect.cy_px
        ri = np.floor(np.nan_to_num(row, nan=-1.0) + 0.5).astype(np.intp)
        ci = np.floor(np.nan_to_num(col_r, nan=-1.0) + 0.5).astype(np.intp)
        view = ok_l & (p[:, 2] > 0) & (ri >= 0) & (ri < h) & (ci >= 0) & (ci < w)
        view[view] = self.right_valid[ri[view], ci[view]]
        k = np.flatnonzero(view)
        decided = ok_l.copy()
        seen = np.zeros(len(s), bool)
        if k.size:
            hit_r = intersect_pixels(cam_r, frame.axes, c_r, self.surface, col_r[k].astype(np.float32),
                                     row[k].astype(np.float32))
            ok_r = _on_surface(grid, hit_r.point_slope)
            dist = np.linalg.norm(s[k].astype(np.float64) - c_r, axis=1)
            seen[k] = ok_r & (hit_r.range_m >= dist - RANGE_TOL_M)
            decided[k] = ok_r
        return decided, seen, view, s


# where a pixel's ray finds no converged hit (Newton stuck at a kink of the bilinear surface), rays through
# other points of the same pixel (block) are tried: offsets in block sizes
RETRY_OFFSETS = ((0.25, 0.25), (-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25))


def visibility(twin: Path, rect: Rectification, keep: Mask, max_cells: int = MAX_CELLS) -> Visibility:
    """Keep pixels (rectified left) whose true epoch-0 ground is visible from both cameras (module doc)."""
    t0 = time.perf_counter()
    grid, frame = reference_surface(twin, 0)
    pair = _Pair(rect, grid, Surface.of(grid, None), frame, valid_mask(rect, "right"))
    h, w = keep.shape
    n_keep = int(keep.sum())
    b = max(1, math.floor(math.sqrt(n_keep / max_cells)))
    while int(_blocks(keep, b).sum()) > max_cells:
        b += 1
    blocks = _blocks(keep, b)
    bi, bj = np.nonzero(blocks)
    rows = np.minimum(bi * b + 0.5 * (b - 1), h - 1).astype(np.float32)
    cols = np.minimum(bj * b + 0.5 * (b - 1), w - 1).astype(np.float32)
    n = bi.size
    decided = np.zeros(n, bool)
    seen_right = np.zeros(n, bool)  # the right ray's first hit is the left pixel's ground
    in_view = np.zeros(n, bool)
    ground = np.full((n, 3), np.nan, np.float32)  # twin slope frame
    for a in range(0, n, CHUNK_RAYS):
        sl = slice(a, min(n, a + CHUNK_RAYS))
        decided[sl], seen_right[sl], in_view[sl], ground[sl] = pair.decide(cols[sl], rows[sl])
    first_try = int(decided.sum())
    for dx, dy in RETRY_OFFSETS:
        k = np.flatnonzero(~decided)
        if not k.size:
            break
        cc = np.clip(cols[k] + np.float32(dx * b), 0, w - 1).astype(np.float32)
        rr = np.clip(rows[k] + np.float32(dy * b), 0, h - 1).astype(np.float32)
        decided[k], seen_right[k], in_view[k], ground[k] = pair.decide(cc, rr)
    vis_block = np.zeros(blocks.shape, bool)
    vis_block[bi, bj] = seen_right | ~decided  # undecided: counted as visible (can only lower visible coverage)
    kr, kc = np.nonzero(keep)
    cell = (kr // b, kc // b)
    index = np.zeros(blocks.shape, np.intp)
    index[bi, bj] = np.arange(n)
    at = index[cell]
    visible = np.zeros((h, w), bool)
    visible[kr, kc] = vis_block[cell]
    nk = max(kr.size, 1)
    n_vis = int(vis_block[cell].sum())
    stats: dict[str, Any] = {
        "keep_pixels": int(kr.size), "visible_pixels": n_vis, "occluded_fraction": 1.0 - n_vis / nk,
        "hidden_from_right_fraction": float(np.sum(decided[at] & in_view[at] & ~seen_right[at])) / nk,
        "outside_right_view_fraction": float(np.sum(decided[at] & ~in_view[at])) / nk,
        "sampled_fraction": float(np.sum(decided[at])) / nk,
        "retried_rays": n - first_try,
        "block_px": b, "rays": int(n), "seconds": time.perf_counter() - t0,
    }
    seen = decided & seen_right
    return Visibility(visible, stats, frame.to_world(ground[seen].astype(np.float64)))
