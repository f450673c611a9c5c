"""Pixel rays and their first intersection with the (moving) twin surface.

For one camera the rays of the distorted pixels are found by inverting the Brown model (fixed point,
float32), rotated into the slope frame, and intersected with the epoch's surface
S_k = {P0(m) + D_k(m)} (shared.twin.scene). The height of S_k above a slope-plane point p is found by
inverting p = m + D_k,uv(m) for the material point m (fixed point: the displacement gradient is small),
then h = h0(m) + D_k,w(m). The ray-surface intersection runs in two passes: a march along the rays of a
coarse pixel lattice finds the first crossing (occlusions), refined by a bracketed Newton; every pixel then
starts Newton from the nearest of its four coarse ranges, and pixels that did not converge, or converged
beyond the farthest of those ranges, are marched individually. Ray points are offsets from a base point
computed in float64, so float32 arithmetic keeps ~0.05 mm precision at 600 m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.geometry.camera import Camera, CameraModel
from shared.twin.fields import F32, GridField

DISP_INVERSION_ITERATIONS = 6
POLISH_ITERATIONS = 2
MIN_STRIDE = 4
MARCH_STEP_M = 0.4
MAX_MARCH_STEPS = 80
SAFE_CLOSE_M = 0.25
NEWTON_TOL_M = 5e-4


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


def _max_slope(values: F32, cell_m: float) -> float:
    """An upper bound of the gradient norm of the bilinear interpolant of a grid."""
    gu = float(np.abs(np.diff(values, axis=1)).max()) / cell_m if values.shape[1] > 1 else 0.0
    gv = float(np.abs(np.diff(values, axis=0)).max()) / cell_m if values.shape[0] > 1 else 0.0
    return float(np.hypot(gu, gv))


LIP_BLOCK_CELLS = 16


def _block_slopes(values: F32, cell_m: float, block: int, dilate: int) -> F32:
    """Per block of block x block cells: a bound of the gradient norm anywhere within `dilate` blocks."""
    gu = np.abs(np.diff(values, axis=1)) / cell_m
    gv = np.abs(np.diff(values, axis=0)) / cell_m
    ny, nx = values.shape
    by, bx = -(-ny // block), -(-nx // block)
    pad_u = np.zeros((by * block, bx * block), np.float32)
    pad_v = np.zeros((by * block, bx * block), np.float32)
    pad_u[: ny, : nx - 1] = gu
    pad_u[: ny, 1: nx] = np.maximum(pad_u[: ny, 1: nx], gu)
    pad_v[: ny - 1, : nx] = gv
    pad_v[1: ny, : nx] = np.maximum(pad_v[1: ny, : nx], gv)
    mu = pad_u.reshape(by, block, bx, block).max(axis=(1, 3))
    mv = pad_v.reshape(by, block, bx, block).max(axis=(1, 3))
    g = np.hypot(mu, mv).astype(np.float32)
    k = 2 * dilate + 1
    return np.asarray(cv2.dilate(g, np.ones((k, k), np.uint8), borderType=cv2.BORDER_REPLICATE), np.float32)


def _block_max(values: F32, block: int, dilate: int) -> F32:
    """Per block: the highest value within `dilate` blocks (an upper envelope of the surface)."""
    ny, nx = values.shape
    by, bx = -(-ny // block), -(-nx // block)
    pad = np.full((by * block, bx * block), -np.inf, np.float32)
    pad[:ny, :nx] = values
    pad[:ny, nx:] = values[:, -1:]
    pad[ny:, :] = pad[ny - 1:ny, :]
    m = pad.reshape(by, block, bx, block).max(axis=(1, 3))
    k = 2 * dilate + 1
    return np.asarray(cv2.dilate(m, np.ones((k, k), np.uint8), borderType=cv2.BORDER_REPLICATE), np.float32)


@dataclass(frozen=True)
class Surface:
    """The surface of one epoch: reference height field, displacement grid and its inverse offset."""

    height: GridField
    displacement: GridField | None
    inverse_offset: GridField | None
    h_min_m: float
    h_max_m: float
    lipschitz: float
    block_slopes: F32 | None = None
    block_envelope: F32 | None = None
    block_m: float = 0.0

    def _block_index(self, pu: F32, pv: F32, shape: tuple[int, ...]) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        j = np.clip(((pu - self.height.u0_m) / self.block_m).astype(np.intp), 0, shape[1] - 1)
        i = np.clip(((pv - self.height.v0_m) / self.block_m).astype(np.intp), 0, shape[0] - 1)
        return i, j

    def local_lipschitz(self, pu: F32, pv: F32) -> F32:
        """A slope bound valid within block_m (in the slope plane) of each point."""
        if self.block_slopes is None:
            return np.full(pu.shape, self.lipschitz, np.float32)
        i, j = self._block_index(pu, pv, self.block_slopes.shape)
        return np.asarray(self.block_slopes[i, j], np.float32)

    def local_envelope(self, pu: F32, pv: F32) -> F32:
        """An upper bound of the surface height within block_m (in the slope plane) of each point."""
        if self.block_envelope is None:
            return np.full(pu.shape, self.h_max_m, np.float32)
        i, j = self._block_index(pu, pv, self.block_envelope.shape)
        return np.asarray(self.block_envelope[i, j], np.float32)

    @classmethod
    def of(cls, height: GridField, displacement: GridField | None) -> Surface:
        """Bundle a height field and displacement with the height bounds the march needs."""
        lo, hi = float(height.values.min()), float(height.values.max())
        slope = _max_slope(height.values, height.cell_m)
        block_m = LIP_BLOCK_CELLS * height.cell_m
        disp_factor, disp_add, reach_m = 1.0, 0.0, 0.0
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
            d_uv = max(_max_slope(displacement.values[..., 0], displacement.cell_m),
                       _max_slope(displacement.values[..., 1], displacement.cell_m))
            if d_uv >= 0.5:
                raise ValueError(f"displacement gradient {d_uv:.2f} too large: the ground would fold over")
            disp_add = _max_slope(displacement.values[..., 2], displacement.cell_m)
            disp_factor = 1.0 / (1.0 - 2.0 * d_uv)
            reach_m = float(np.abs(displacement.values[..., :2]).max())
            slope = (slope + disp_add) * disp_factor
        dilate = 1 + math.ceil(reach_m / block_m)
        blocks = (_block_slopes(height.values, height.cell_m, LIP_BLOCK_CELLS, dilate) + disp_add) * disp_factor
        up = 0.0 if displacement is None else max(0.0, float(displacement.values[..., 2].max()))
        envelope = _block_max(height.values, LIP_BLOCK_CELLS, dilate) + np.float32(up + 0.01)
        return cls(height, displacement, inverse, lo - 0.05, hi + 0.05, 1.05 * slope + 1e-3,
                   (1.05 * blocks + 1e-3).astype(np.float32), envelope, block_m)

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


Base = tuple[F32, F32, F32]


def _base(c: NDArray[np.float64], du: F32, dv: F32, dw: F32, t0: F32) -> Base:
    """Ray points at t0, computed in float64 so that offsets along the ray stay precise in float32."""
    t = t0.astype(np.float64)
    return ((c[0] + t * du).astype(np.float32), (c[1] + t * dv).astype(np.float32),
            (c[2] + t * dw).astype(np.float32))


def _newton(surface: Surface, b: Base, du: F32, dv: F32, dw: F32, s: F32,
            iterations: int, lo: F32 | None = None, hi: F32 | None = None) -> tuple[F32, F32]:
    """Safeguarded Newton on f(s) = w(s) - H(u(s), v(s)) along rays b + s d; returns s and the last |f|.

    Each pixel keeps a bracket (last s above, last s below the surface); a Newton step that leaves it is
    replaced by bisection, so the kinks of the bilinear surface cannot make it cycle. Converged pixels
    leave the working set.
    """
    s = s.copy()
    res = np.full_like(s, np.inf)
    lo = np.full_like(s, -np.inf) if lo is None else lo.copy()
    hi = np.full_like(s, np.inf) if hi is None else hi.copy()
    act: NDArray[np.intp] | None = None  # None: all pixels
    bu, bv, bw, cu, cv, cw = b[0], b[1], b[2], du, dv, dw
    sa, la, ha = s, lo, hi
    for _ in range(iterations):
        h, hu, hv, _, _ = surface.evaluate(bu + sa * cu, bv + sa * cv)
        f = bw + sa * cw - h
        la = np.where(f > 0, sa, la)
        ha = np.where(f < 0, sa, ha)
        fp = np.minimum(cw - hu * cu - hv * cv, np.float32(-0.05))
        step = sa - f / fp
        inside = (step >= la) & (step <= ha)
        bounded = np.isfinite(la) & np.isfinite(ha)
        mid = 0.5 * (np.where(bounded, la, 0.0) + np.where(bounded, ha, 0.0))
        sa = np.where(inside | ~bounded, step, mid).astype(np.float32)
        af = np.abs(f)
        if act is None:
            s, res, lo, hi = sa, af, la, ha
        else:
            s[act], res[act], lo[act], hi[act] = sa, af, la, ha
        keep = af >= np.float32(NEWTON_TOL_M / 8)
        if keep.all():
            continue
        act = np.flatnonzero(keep) if act is None else act[keep]
        if not act.size:
            break
        bu, bv, bw, cu, cv, cw = b[0][act], b[1][act], b[2][act], du[act], dv[act], dw[act]
        sa, la, ha = s[act], lo[act], hi[act]
    return s, res


def _march(surface: Surface, b: Base, du: F32, dv: F32, dw: F32,
           t_end: F32) -> tuple[F32, NDArray[np.bool_]]:
    """First intersection along each ray b + s d after s = 0 (up to t_end), refined by Newton.

    Steps are the larger of two safe steps and a fixed one: down to the local upper envelope of the surface
    (block maxima), and f / (|d_w| + L |d_uv|) with L a local slope bound (the surface cannot rise faster);
    the fixed step (MARCH_STEP_M in the slope plane) only skips features smaller than itself. A ray stops
    when it is within SAFE_CLOSE_M above the surface or has crossed it (then the last two points bracket
    the root for the safeguarded Newton).
    """
    n = t_end.shape[0]
    c = b
    duv = np.sqrt(du * du + dv * dv)
    max_step = (np.float32(surface.block_m) / np.maximum(duv, 1e-3)).astype(np.float32)
    fixed = (np.float32(MARCH_STEP_M) / np.maximum(duv, 1e-3)).astype(np.float32)
    t = np.zeros(n, np.float32)
    lo = np.full(n, -np.inf, np.float32)
    hi = np.full(n, np.inf, np.float32)
    prev = np.zeros(n, np.float32)
    active = np.arange(n)
    for _ in range(MAX_MARCH_STEPS):
        ta = t[active]
        pu, pv = c[0][active] + ta * du[active], c[1][active] + ta * dv[active]
        pw = c[2][active] + ta * dw[active]
        h, _, _, _, _ = surface.evaluate(pu, pv)
        f = pw - h
        crossed = f < 0.0
        close = ~crossed & (f < SAFE_CLOSE_M)
        done = crossed | close | (ta > t_end[active])
        idx = active[crossed]
        lo[idx], hi[idx] = prev[idx], ta[crossed]
        t[idx] = 0.5 * (prev[idx] + ta[crossed])
        lo[active[close]] = ta[close]
        keep = ~done
        active, ta, f, pu, pv, pw = active[keep], ta[keep], f[keep], pu[keep], pv[keep], pw[keep]
        if not active.size:
            break
        denom = -dw[active] + surface.local_lipschitz(pu, pv) * duv[active]
        gap = np.maximum(pw - surface.local_envelope(pu, pv), 0.0) / -dw[active]
        step = np.minimum(np.maximum(np.maximum(f / denom, gap), fixed[active]), max_step[active])
        prev[active] = ta
        t[active] = ta + step
    s, res = _newton(surface, c, du, dv, dw, t, 8, lo, hi)
    return s, (res < NEWTON_TOL_M) & (s <= t_end + 1.0)


def intersect_pixels(camera: Camera, axes: NDArray[np.float64], centre_slope: NDArray[np.float64],
                     surface: Surface, u: F32, v: F32, t_guess: F32 | None = None,
                     t_limit: F32 | None = None) -> Hits:
    """First surface hit of the rays of pixels (u, v) (1-D arrays); marched unless a guess is given.

    With a guess (the nearest coarse range), Newton starts there; results not converged, or beyond t_limit
    (the farthest coarse range around the pixel) by more than a metre, are marched instead.
    """
    c = np.asarray(centre_slope, np.float64)
    du, dv, dw = _rays_slope(camera, axes, u, v)
    if np.any(dw >= 0.0):
        raise ValueError("a pixel ray points away from the slope")
    t_top = ((surface.h_max_m - c[2]) / dw).astype(np.float32)
    t_bot = ((surface.h_min_m - c[2]) / dw).astype(np.float32)
    if t_guess is None:
        t0 = t_top
        s, ok = _march(surface, _base(c, du, dv, dw, t0), du, dv, dw, t_bot - t0)
    else:
        t0 = t_guess.astype(np.float32)
        s, res = _newton(surface, _base(c, du, dv, dw, t0), du, dv, dw, np.zeros_like(t0), 10)
        limit = t0 + 5.0 if t_limit is None else t_limit
        ok = (res < NEWTON_TOL_M) & (s > -1.0) & (t0 + s < limit + 1.0)
        bad = np.flatnonzero(~ok)
        if bad.size:
            t0 = t0.copy()
            t0[bad] = t_top[bad]
            sb, okb = _march(surface, _base(c, du[bad], dv[bad], dw[bad], t_top[bad]), du[bad], dv[bad], dw[bad],
                             t_bot[bad] - t_top[bad])
            s[bad], ok[bad] = sb, okb
    b = _base(c, du, dv, dw, t0)
    pu, pv, pw = b[0] + s * du, b[1] + s * dv, b[2] + s * dw
    mu, mv, _ = surface.material(pu, pv)
    return Hits((t0 + s).astype(np.float32), np.stack([pu, pv, pw], axis=-1), mu, mv, ok)


def coarse_depth(camera: Camera, axes: NDArray[np.float64], centre_slope: NDArray[np.float64],
                 surface: Surface, stride: int) -> tuple[F32, NDArray[np.intp], NDArray[np.intp]]:
    """Marched ranges on a lattice of every stride-th pixel (plus the last row and column)."""
    w, h = camera.model.width_px, camera.model.height_px
    cols = np.unique(np.append(np.arange(0, w, stride), w - 1))
    rows = np.unique(np.append(np.arange(0, h, stride), h - 1))
    uu, vv = np.meshgrid(cols.astype(np.float32), rows.astype(np.float32))
    hits = intersect_pixels(camera, axes, centre_slope, surface, uu.ravel(), vv.ravel())
    return hits.range_m.reshape(uu.shape), rows, cols


def nearest_depth(coarse: F32, rows: NDArray[np.intp], cols: NDArray[np.intp],
                  r: NDArray[np.intp], width: int) -> tuple[F32, F32]:
    """The smallest and largest of the four coarse ranges around each pixel of rows r ((len(r), width) each).

    Starting Newton from the nearest neighbouring surface keeps pixels next to an occluding edge on the
    occluder rather than on the hidden ground behind it; a result beyond the largest is not trusted.
    """
    ri = np.clip(np.searchsorted(rows, r, side="right") - 1, 0, len(rows) - 2)
    c = np.arange(width)
    ci = np.clip(np.searchsorted(cols, c, side="right") - 1, 0, len(cols) - 2)
    a, b = coarse[ri][:, ci], coarse[ri][:, ci + 1]
    cc, d = coarse[ri + 1][:, ci], coarse[ri + 1][:, ci + 1]
    lo = np.minimum(np.minimum(a, b), np.minimum(cc, d)).astype(np.float32)
    hi = np.maximum(np.maximum(a, b), np.maximum(cc, d)).astype(np.float32)
    return lo, hi
