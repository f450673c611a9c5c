"""Forward intersection of rectified disparities to world coordinates, with per-point precision.

For a rectified left pixel (x, y) with disparity d (rectify.py), the point in the rectified left camera
frame is P = (Z (x - cx) / f, Z (y - cy) / f, Z) with Z = f B / (d - doffs). Error propagation of the
matching precision sigma_d (the image coordinates of the master grid are exact):

    dP/dd = -(Z / (d - doffs)) (P / Z) = -(Z^2 / (f B)) ((x - cx) / f, (y - cy) / f, 1),
    sigma_P = |dP/dd| sigma_d   (along the left ray),   sigma_Z = Z^2 / (f B) sigma_d.

This is the relation behind seed 002 sect. 2.2 (5.5-9 cm at 0.25 px, B = 150 m, Z = 500-650 m, f = 7800 px).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from server.pipeline.rectify import Rectification

Array = NDArray[np.float64]
F32 = NDArray[np.float32]
BLOCK_ROWS = 8192  # rows per matrix product in rows_times


def rows_times(a: Array, m: Array) -> Array:
    """a @ m for many rows a (N, 3) and a small m (3, k), BLOCK_ROWS rows at a time.

    OpenBLAS runs a product this small on the calling thread; a whole strip's (2 M rows) starts its thread
    team, whose threads then spin beside the matcher's (5 % of the surface stage's CPU on the full-res twin).
    Each row is the same kernel's product either way: the result is the same to the bit (tested). A block
    is never a single row (unless a is): numpy takes a vector-matrix product for one, another kernel.
    """
    n = a.shape[0]
    out = np.empty((n, m.shape[1]), np.result_type(a, m))
    edges = list(range(0, n, BLOCK_ROWS)) or [0]
    if len(edges) > 1 and n - edges[-1] == 1:
        edges.pop()  # the one-row tail joins the block before it
    for r0, r1 in itertools.pairwise([*edges, n]):
        np.matmul(a[r0:r1], m, out=out[r0:r1])
    return out


@dataclass(frozen=True)
class PointCloud:
    """Triangulated points in world coordinates with colour, precision and their rectified pixel."""

    xyz_m: Array  # (N, 3) world
    rgb: NDArray[np.uint8]  # (N, 3)
    sigma_m: F32  # (N,) 1-sigma along the left ray
    pixel_rc: NDArray[np.int32]  # (N, 2) rectified left row, col

    def __len__(self) -> int:
        return int(self.xyz_m.shape[0])


def depth_precision_m(depth_m: float, focal_px: float, baseline_m: float, sigma_d_px: float) -> float:
    """Theoretical depth precision of a normal-case pair: sigma_Z = Z^2 / (f B) sigma_d."""
    return depth_m * depth_m / (focal_px * baseline_m) * sigma_d_px


def triangulate(rect: Rectification, disparity_px: F32, sigma_px: F32, colour: NDArray[np.uint8],
                mask: NDArray[np.bool_] | None = None, min_parallax_px: float = 1e-3,
                row0: int = 0) -> PointCloud:
    """World points of every valid rectified left pixel (colour: rectified left image, grey or BGR).

    disparity and sigma may be a strip of rows starting at row0; colour and mask cover the whole image.
    """
    n_rows = disparity_px.shape[0]
    ok = np.isfinite(disparity_px) & np.isfinite(sigma_px)
    if mask is not None:
        ok &= mask[row0:row0 + n_rows]
    parallax = disparity_px - np.float32(rect.doffs_px)
    ok &= parallax > min_parallax_px
    srows, cols = np.nonzero(ok)
    par = parallax[srows, cols].astype(np.float64)
    rows = srows + row0
    f, b = rect.focal_px, rect.baseline_m
    z = f * b / par
    xn = (cols - rect.cx_left_px) / f
    yn = (rows - rect.cy_px) / f
    p_rect = np.stack([xn * z, yn * z, z], axis=1)
    xyz = rect.left.pose.centre_m + rows_times(p_rect, rect.r_cw_rect.T)
    ray_len = np.sqrt(xn * xn + yn * yn + 1.0)
    sigma = (z * z / (f * b) * ray_len * sigma_px[srows, cols]).astype(np.float32)
    picked = colour[rows, cols]
    rgb = np.repeat(picked[:, None], 3, axis=1) if colour.ndim == 2 else picked[:, ::-1]  # BGR -> RGB
    return PointCloud(xyz, np.ascontiguousarray(rgb, dtype=np.uint8), sigma,
                      np.stack([rows, cols], axis=1).astype(np.int32))


def predicted_disparity(rect: Rectification, xyz_m: Array) -> tuple[Array, Array, Array]:
    """Rectified left pixel (col, row) and disparity of world points, e.g. of a reference surface."""
    p = rows_times(np.asarray(xyz_m, float) - rect.left.pose.centre_m, rect.r_cw_rect)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        col = rect.focal_px * p[:, 0] / z + rect.cx_left_px
        row = rect.focal_px * p[:, 1] / z + rect.cy_px
        d = rect.focal_px * rect.baseline_m / z + rect.doffs_px
    return col, row, d
