"""Pixel rays and their first intersection with the (moving) twin surface.

For one camera the rays of the distorted pixels are found by inverting the Brown model (fixed point,
float32), rotated into the slope frame, and intersected with the epoch's surface
S_k = {P0(m) + D_k(m)} (shared.twin.scene). The height of S_k above a slope-plane point p is found by
inverting p = m + D_k,uv(m) for the material point m (fixed point: the displacement gradient is small),
then h = h0(m) + D_k,w(m). The ray-surface intersection runs in two passes: a march along the rays of a
coarse pixel lattice finds the first sign change (occlusions), refined by Newton; every pixel then starts
Newton from the interpolated coarse depth, and pixels whose Newton result is far from that start (near an
occluding edge) or did not converge are marched individually.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from shared.geometry.camera import Camera, CameraModel
from shared.twin.fields import F32, GridField

DISP_INVERSION_ITERATIONS = 6
POLISH_ITERATIONS = 3
MIN_STRIDE = 4
MARCH_STEP_M = 0.6
NEWTON_TOL_M = 1e-4


def undistorted_normalised(model: CameraModel, u: F32, v: F32, iterations: int = 6) -> tuple[F32, F32]:
    """Normalised undistorted coordinates of distorted pixels (the inverse of CameraModel.distort_normalised)."""
    xd = ((u - np.float32(model.cx_px)) * np.float32(1.0 / model.fx_px)).astype(np.float32)
    yd = ((v - np.float32(model.cy_px)) * np.float32(1.0 / model.fy_px)).astype(np.float32)
    k1, k2, k3 = np.float32(model.k1), np.float32(model.k2), np.float32(model.k3)
    p1, p2 = np.float32(model.p1), np.float32(model.p2)
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xy = x * y
        dx = 2.0 * p1 * xy + p2 * (r2 + 2.0 * x * x)
        dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * xy
        x = (xd - dx) / radial
        y = (yd - dy) / radial
    return x.astype(np.float32), y.astype(np.float32)


@dataclass(frozen=True)
class Surface:
    """The surface of one epoch: reference height field, displacement grid and its inverse offset."""

    height: GridField
    displacement: GridField | None
    inverse_offset: GridField | None
    h_min_m: float
    h_max_m: float

    @classmethod
    def of(cls, height: GridField, displacement: GridField | None) -> Surface:
        """Bundle a height field and displacement with the height bounds the march needs."""
        lo, hi = float(height.values.min()), float(height.values.max())
        inverse = None
        if displacement is not None:
            dw = displacement.values[..., 2]
            lo, hi = lo + min(0.0, float(dw.min())), hi + max(0.0, float(dw.max()))
            gu, gv = displacement.axes()
            pu, pv = (a.astype(np.float32).ravel() for a in np.meshgrid(gu, gv))
            mu, mv = pu.copy(), pv.copy()
            for _ in range(4 * DISP_INVERSION_ITERATIONS):
                d = displacement.sample(mu, mv)
                mu, mv = pu - d[:, 0], pv - d[:, 1]
            off = np.stack([pu - mu, pv - mv], axis=-1).reshape(len(gv), len(gu), 2)
            inverse = GridField(displacement.u0_m, displacement.v0_m, displacement.cell_m, off.astype(np.float32))
        return cls(height, displacement, inverse, lo - 0.05, hi + 0.05)

    def material(self, pu: F32, pv: F32) -> tuple[F32, F32, F32]:
        """Material point (mu, mv) under slope-plane point p, and the normal displacement there.

        Solves p = m + D_uv(m): start from the tabulated inverse offset, then fixed-point polish
        (each step shrinks the error by the displacement gradient, ~0.1).
        """
        disp, inv = self.displacement, self.inverse_offset
        if disp is None or inv is None:
            return pu, pv, np.zeros_like(pu)
        mu, mv = pu.copy(), pv.copy()
        inside = disp.contains(pu, pv)
        dw = np.zeros_like(pu)
        if not inside.any():
            return mu, mv, dw
        qu, qv = pu[inside], pv[inside]
        e = inv.sample(qu, qv)
        su, sv = qu - e[:, 0], qv - e[:, 1]
        for _ in range(POLISH_ITERATIONS):
            d = disp.sample(su, sv)
            su, sv = qu - d[:, 0], qv - d[:, 1]
        mu[inside], mv[inside], dw[inside] = su, sv, d[:, 2]
        return mu, mv, dw

    def evaluate(self, pu: F32, pv: F32) -> tuple[F32, F32, F32, F32, F32]:
        """Surface height over p, its (reference) slope along u and v, and the material point."""
        mu, mv, dw = self.material(pu, pv)
        h, hu, hv = self.height.sample_with_gradient(mu, mv)
        return h + dw, hu, hv, mu, mv


@dataclass(frozen=True)
class Hits:
    """Per-pixel first intersection: ray parameter (range in metres), slope-frame point, material point."""

    range_m: F32
    point_slope: NDArray[np.float32]
    material_u: F32
    material_v: F32
    converged: NDArray[np.bool_]


def _rays_slope(camera: Camera, axes: NDArray[np.float64], u: F32, v: F32) -> tuple[F32, F32, F32]:
    x, y = undistorted_normalised(camera.model, u, v)
    norm = np.sqrt(x * x + y * y + 1.0)
    m = (axes @ camera.pose.r_cw).astype(np.float32)
    du = (m[0, 0] * x + m[0, 1] * y + m[0, 2]) / norm
    dv = (m[1, 0] * x + m[1, 1] * y + m[1, 2]) / norm
    dw = (m[2, 0] * x + m[2, 1] * y + m[2, 2]) / norm
    return du.astype(np.float32), dv.astype(np.float32), dw.astype(np.float32)


def _newton(surface: Surface, c: NDArray[np.float32], du: F32, dv: F32, dw: F32, t: F32,
            iterations: int) -> tuple[F32, F32]:
    """Newton on f(t) = w(t) - H(u(t), v(t)); returns t and the last |f|."""
    f = np.zeros_like(t)
    for _ in range(iterations):
        pu, pv, pw = c[0] + t * du, c[1] + t * dv, c[2] + t * dw
        h, hu, hv, _, _ = surface.evaluate(pu, pv)
        f = pw - h
        fp = dw - hu * du - hv * dv
        fp = np.minimum(fp, np.float32(-0.05))
        t = t - f / fp
    return t, np.abs(f)


def _march(surface: Surface, c: NDArray[np.float32], du: F32, dv: F32, dw: F32,
           t_start: F32, t_end: F32) -> tuple[F32, NDArray[np.bool_]]:
    """First sign change of f along each ray between t_start and t_end, refined by Newton."""
    n = t_start.shape[0]
    step = (np.float32(MARCH_STEP_M) / np.maximum(np.sqrt(du * du + dv * dv), 0.05)).astype(np.float32)
    t_lo = t_start.copy()
    t_hi = t_end.copy()
    found = np.zeros(n, bool)
    active = np.arange(n)
    t_cur = t_start.copy()
    f_prev = None
    while active.size:
        tc = t_cur[active]
        pu, pv, pw = c[0] + tc * du[active], c[1] + tc * dv[active], c[2] + tc * dw[active]
        h, _, _, _, _ = surface.evaluate(pu, pv)
        f = pw - h
        if f_prev is not None:
            hit = f <= 0.0
            idx = active[hit]
            found[idx] = True
            t_hi[idx] = tc[hit]
            t_lo[idx] = tc[hit] - step[idx]
            keep = ~hit & (tc < t_end[active])
        else:
            keep = f > 0.0
            found[active[~keep]] = True  # already below the surface at the start: take the start
            t_hi[active[~keep]] = tc[~keep]
            t_lo[active[~keep]] = tc[~keep]
        active = active[keep]
        f_prev = f[keep]
        t_cur[active] += step[active]
    # bisect the bracket a few times, then Newton
    for _ in range(4):
        mid = 0.5 * (t_lo + t_hi)
        pu, pv, pw = c[0] + mid * du, c[1] + mid * dv, c[2] + mid * dw
        h, _, _, _, _ = surface.evaluate(pu, pv)
        above = (pw - h) > 0.0
        t_lo = np.where(above, mid, t_lo)
        t_hi = np.where(above, t_hi, mid)
    t, res = _newton(surface, c, du, dv, dw, (0.5 * (t_lo + t_hi)).astype(np.float32), 4)
    return t, found & (res < NEWTON_TOL_M)


def intersect_pixels(camera: Camera, axes: NDArray[np.float64], centre_slope: NDArray[np.float64],
                     surface: Surface, u: F32, v: F32, t_guess: F32 | None = None) -> Hits:
    """First surface hit of the rays of pixels (u, v) (1-D arrays); marched unless a guess is given."""
    c = centre_slope.astype(np.float32)
    du, dv, dw = _rays_slope(camera, axes, u, v)
    if np.any(dw >= 0.0):
        raise ValueError("a pixel ray points away from the slope")
    t_top = ((np.float32(surface.h_max_m) - c[2]) / dw).astype(np.float32)
    t_bot = ((np.float32(surface.h_min_m) - c[2]) / dw).astype(np.float32)
    if t_guess is None:
        t, ok = _march(surface, c, du, dv, dw, t_top, t_bot)
    else:
        t, res = _newton(surface, c, du, dv, dw, t_guess, 4)
        ok = (res < NEWTON_TOL_M) & (np.abs(t - t_guess) < 0.5)
        bad = np.flatnonzero(~ok)
        if bad.size:
            tb, okb = _march(surface, c, du[bad], dv[bad], dw[bad], t_top[bad], t_bot[bad])
            t[bad], ok[bad] = tb, okb
    pu, pv, pw = c[0] + t * du, c[1] + t * dv, c[2] + t * dw
    mu, mv, _ = surface.material(pu, pv)
    return Hits(t, np.stack([pu, pv, pw], axis=-1), mu, mv, ok)


def coarse_depth(camera: Camera, axes: NDArray[np.float64], centre_slope: NDArray[np.float64],
                 surface: Surface, stride: int) -> tuple[F32, NDArray[np.intp], NDArray[np.intp]]:
    """Marched ranges on a lattice of every stride-th pixel (plus the last row and column)."""
    w, h = camera.model.width_px, camera.model.height_px
    cols = np.unique(np.append(np.arange(0, w, stride), w - 1))
    rows = np.unique(np.append(np.arange(0, h, stride), h - 1))
    uu, vv = np.meshgrid(cols.astype(np.float32), rows.astype(np.float32))
    hits = intersect_pixels(camera, axes, centre_slope, surface, uu.ravel(), vv.ravel())
    return hits.range_m.reshape(uu.shape), rows, cols


def interpolate_depth(coarse: F32, rows: NDArray[np.intp], cols: NDArray[np.intp],
                      r: NDArray[np.intp], width: int) -> F32:
    """Bilinear interpolation of the coarse range lattice at image rows r, all columns (shape (len(r), width))."""
    ri = np.clip(np.searchsorted(rows, r, side="right") - 1, 0, len(rows) - 2)
    ar = ((r - rows[ri]) / (rows[ri + 1] - rows[ri])).astype(np.float32)
    c = np.arange(width)
    ci = np.clip(np.searchsorted(cols, c, side="right") - 1, 0, len(cols) - 2)
    ac = ((c - cols[ci]) / (cols[ci + 1] - cols[ci])).astype(np.float32)
    top = coarse[ri][:, ci] * (1 - ac) + coarse[ri][:, ci + 1] * ac
    bot = coarse[ri + 1][:, ci] * (1 - ac) + coarse[ri + 1][:, ci + 1] * ac
    return (top * (1 - ar[:, None]) + bot * ar[:, None]).astype(np.float32)
