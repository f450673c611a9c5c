"""Rasters the twin is made of: band-limited noise, and bilinear fields sampled exactly in numpy.

A `GridField` is the *definition* of a continuous function: bilinear interpolation of its samples
(sample (i, j) sits at u = u0 + j * cell, v = v0 + i * cell). Renderer and truth both use it, so the truth
files describe exactly the surface and motion that were rendered.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import scipy.fft as sp_fft
from numpy.typing import NDArray

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


def band_noise(rng: np.random.Generator, shape: tuple[int, int], cell_m: float, min_wavelength_m: float,
               max_wavelength_m: float, beta: float = 1.0) -> F32:
    """Gaussian noise with power ~ f**-(2*beta) between two wavelengths, zero mean, unit std.

    Periodic over the raster when min_wavelength_m < 6 cells; otherwise generated on a coarser lattice
    (3 samples per shortest wavelength) and upsampled bicubically, which is much cheaper.
    """
    k = max(1, int(min_wavelength_m / (3.0 * cell_m)))
    if k > 1:
        coarse_shape = (shape[0] // k + 4, shape[1] // k + 4)
        coarse = band_noise(rng, coarse_shape, cell_m * k, min_wavelength_m, max_wavelength_m, beta)
        up = cv2.resize(coarse, (coarse_shape[1] * k, coarse_shape[0] * k), interpolation=cv2.INTER_CUBIC)
        out = np.ascontiguousarray(up[k:k + shape[0], k:k + shape[1]], dtype=np.float32)
    else:
        fshape = (sp_fft.next_fast_len(shape[0], real=True), sp_fft.next_fast_len(shape[1], real=True))
        white = rng.standard_normal(fshape, dtype=np.float32)
        spec = sp_fft.rfft2(white)
        fy = np.fft.fftfreq(fshape[0], d=cell_m).astype(np.float32)[:, None]
        fx = np.fft.rfftfreq(fshape[1], d=cell_m).astype(np.float32)[None, :]
        f2 = fy * fy + fx * fx
        f_lo2, f_hi2 = np.float32(1.0 / max_wavelength_m**2), np.float32(1.0 / min_wavelength_m**2)
        amp = np.power(np.maximum(f2, f_lo2), np.float32(-beta / 2.0))
        # smooth band edges avoid ringing: 1 / (1 + (f/f_hi)^8) and 1 - 1 / (1 + (f/f_lo)^4)
        x = f2 / f_hi2
        x *= x
        amp /= 1.0 + x * x
        y = f2 / f_lo2
        amp *= 1.0 - 1.0 / (1.0 + y * y)
        amp[0, 0] = 0.0
        full = sp_fft.irfft2(spec * amp, s=fshape)
        out = np.ascontiguousarray(full[: shape[0], : shape[1]], dtype=np.float32)
    std = float(out.std())
    return ((out - float(out.mean())) / (std if std > 0 else 1.0)).astype(np.float32)


def smoothstep(edge0: float, edge1: float, x: F32) -> F32:
    """Hermite step from 0 at edge0 to 1 at edge1."""
    t = np.clip((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return np.asarray(t * t * (3.0 - 2.0 * t), dtype=np.float32)


@dataclass(frozen=True)
class GridField:
    """A bilinear field over the slope plane: values (ny, nx[, c]) at u0 + j*cell, v0 + i*cell."""

    u0_m: float
    v0_m: float
    cell_m: float
    values: F32

    @property
    def shape(self) -> tuple[int, int]:
        """Rows (along v) and columns (along u)."""
        return int(self.values.shape[0]), int(self.values.shape[1])

    def axes(self) -> tuple[F64, F64]:
        """Sample coordinates along u and along v."""
        ny, nx = self.shape
        u = self.u0_m + self.cell_m * np.arange(nx, dtype=np.float64)
        v = self.v0_m + self.cell_m * np.arange(ny, dtype=np.float64)
        return u.astype(np.float64), v.astype(np.float64)

    def _cells(self, u: F32, v: F32) -> tuple[NDArray[np.intp], F32, F32]:
        ny, nx = self.shape
        fx = (u - np.float32(self.u0_m)) * np.float32(1.0 / self.cell_m)
        fy = (v - np.float32(self.v0_m)) * np.float32(1.0 / self.cell_m)
        fx = np.clip(fx, 0.0, nx - 1.0001, out=fx)
        fy = np.clip(fy, 0.0, ny - 1.0001, out=fy)
        # float32 cannot hold n - 1.0001 beyond ~1000 cells: the last cell's index is clamped as an integer too
        jx = np.minimum(fx.astype(np.intp), max(nx - 2, 0))
        iy = np.minimum(fy.astype(np.intp), max(ny - 2, 0))
        ax = (fx - jx).astype(np.float32)
        ay = (fy - iy).astype(np.float32)
        return iy * nx + jx, ax, ay

    def sample(self, u: F32, v: F32) -> F32:
        """Bilinear value at (u, v) (clamped to the grid): shape of u, plus channels if any."""
        idx, ax, ay = self._cells(u, v)
        nx = self.shape[1]
        if self.values.ndim == 2:
            flat = self.values.reshape(-1)
            a00, a01 = np.take(flat, idx), np.take(flat, idx + 1)
            a10, a11 = np.take(flat, idx + nx), np.take(flat, idx + nx + 1)
        else:
            rows: F32 = self.values.reshape(self.shape[0] * nx, -1)
            a00, a01 = np.take(rows, idx, axis=0), np.take(rows, idx + 1, axis=0)
            a10, a11 = np.take(rows, idx + nx, axis=0), np.take(rows, idx + nx + 1, axis=0)
            axc, ayc = ax[..., None], ay[..., None]
            top2 = a00 + (a01 - a00) * axc
            bot2 = a10 + (a11 - a10) * axc
            return (top2 + (bot2 - top2) * ayc).astype(np.float32)
        top = a00 + (a01 - a00) * ax
        bot = a10 + (a11 - a10) * ax
        return (top + (bot - top) * ay).astype(np.float32)

    def sample_with_gradient(self, u: F32, v: F32) -> tuple[F32, F32, F32]:
        """Bilinear value of a one-channel field and its exact partial derivatives along u and v."""
        idx, ax, ay = self._cells(u, v)
        nx = self.shape[1]
        flat = self.values.reshape(-1)
        a00 = np.take(flat, idx)
        a01 = np.take(flat, idx + 1)
        a10 = np.take(flat, idx + nx)
        a11 = np.take(flat, idx + nx + 1)
        dtop = a01 - a00
        dbot = a11 - a10
        top = a00 + dtop * ax
        bot = a10 + dbot * ax
        h = top + (bot - top) * ay
        inv = np.float32(1.0 / self.cell_m)
        hu = (dtop + (dbot - dtop) * ay) * inv
        hv = (bot - top) * inv
        return h.astype(np.float32), hu.astype(np.float32), hv.astype(np.float32)

    def contains(self, u: F32, v: F32) -> NDArray[np.bool_]:
        """True where (u, v) lies inside the grid."""
        ny, nx = self.shape
        return ((u >= self.u0_m) & (u <= self.u0_m + (nx - 1) * self.cell_m)
                & (v >= self.v0_m) & (v <= self.v0_m + (ny - 1) * self.cell_m))
