"""Raster grid geometry without files: pixel sizes in metres, sub-pixel shifts, bilinear sampling."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class GridGeometry:
    """Affine grid geometry: (a, b, c, d, e, f) maps (col, row) to CRS x = a*col + b*row + c, y = d*col + e*row + f.

    ``geographic`` means x/y are degrees (longitude/latitude); ``linear_unit_m`` is metres per CRS unit
    otherwise (1 for metres, 0.3048 for feet).
    """

    transform: tuple[float, float, float, float, float, float]
    shape: tuple[int, int]
    geographic: bool = False
    linear_unit_m: float = 1.0

    def centre_xy(self) -> tuple[float, float]:
        """CRS coordinates of the grid centre."""
        a, b, c, d, e, f = self.transform
        col, row = self.shape[1] / 2.0, self.shape[0] / 2.0
        return (a * col + b * row + c, d * col + e * row + f)

    def metres_per_unit(self) -> tuple[float, float]:
        """Metres per CRS unit along x (east) and y (north) at the grid centre (WGS84 series for degrees)."""
        if not self.geographic:
            return (self.linear_unit_m, self.linear_unit_m)
        lat = math.radians(self.centre_xy()[1])
        m_lat = 111132.954 - 559.822 * math.cos(2 * lat) + 1.175 * math.cos(4 * lat)
        m_lon = 111412.84 * math.cos(lat) - 93.5 * math.cos(3 * lat)
        return (m_lon, m_lat)

    def pixel_offset_to_metres(self, dcol: float, drow: float) -> tuple[float, float]:
        """Ground offset (east, north) in metres of a move by (dcol, drow) pixels."""
        a, b, _, d, e, _ = self.transform
        mx, my = self.metres_per_unit()
        return ((a * dcol + b * drow) * mx, (d * dcol + e * drow) * my)

    def metres_to_pixel_offset(self, east_m: float, north_m: float) -> tuple[float, float]:
        """Pixel move (dcol, drow) for a ground offset (east, north) in metres."""
        a, b, _, d, e, _ = self.transform
        mx, my = self.metres_per_unit()
        det = a * e - b * d
        ux, uy = east_m / mx, north_m / my
        return ((e * ux - b * uy) / det, (-d * ux + a * uy) / det)

    def pixel_size_m(self) -> tuple[float, float]:
        """Ground size (width, height) of one pixel in metres."""
        ex, nx = self.pixel_offset_to_metres(1.0, 0.0)
        ey, ny = self.pixel_offset_to_metres(0.0, 1.0)
        return (math.hypot(ex, nx), math.hypot(ey, ny))


def shift_bilinear(array: FloatArray, dcol: float, drow: float) -> FloatArray:
    """out[r, c] = array(r - drow, c - dcol) by bilinear interpolation; NaN outside or next to NaN."""
    rows, cols = array.shape
    icol, irow = math.floor(dcol), math.floor(drow)
    fc, fr = dcol - icol, drow - irow
    # out[r, c] samples array at row r - irow - fr, i.e. between rows r - irow - 1 (weight fr) and r - irow.
    src = np.pad(array.astype(np.float64, copy=False), 1, constant_values=np.nan)
    # index into padded source: source row s maps to padded s + 1
    r0 = np.arange(rows) - irow  # upper sample row (weight 1 - fr) in source coordinates
    c0 = np.arange(cols) - icol
    rr = np.clip(r0, -1, rows) + 1
    rr1 = np.clip(r0 - 1, -1, rows) + 1
    cc = np.clip(c0, -1, cols) + 1
    cc1 = np.clip(c0 - 1, -1, cols) + 1
    out = np.zeros((rows, cols))
    wr0, wc0 = 1.0 - fr, 1.0 - fc
    for r_idx, c_idx, weight in ((rr, cc, wr0 * wc0), (rr, cc1, wr0 * fc), (rr1, cc, fr * wc0),
                                 (rr1, cc1, fr * fc)):
        if weight > 0.0:  # a zero-weight neighbour must not spread its NaN
            out += weight * src[np.ix_(r_idx, c_idx)]
    return out


def sample_bilinear(array: FloatArray, cols: FloatArray, rows: FloatArray) -> FloatArray:
    """Bilinear samples of array at fractional (col, row); NaN outside the grid or next to NaN."""
    h, w = array.shape
    finite = np.isfinite(cols) & np.isfinite(rows)
    cols = np.where(finite, cols, -2.0)
    rows = np.where(finite, rows, -2.0)
    c0 = np.floor(cols).astype(np.int64)
    r0 = np.floor(rows).astype(np.int64)
    fc = cols - c0
    fr = rows - r0
    inside = (c0 >= 0) & (r0 >= 0) & (c0 < w) & (r0 < h)
    c0c = np.clip(c0, 0, w - 1)
    r0c = np.clip(r0, 0, h - 1)
    c1c = np.clip(c0 + 1, 0, w - 1)
    r1c = np.clip(r0 + 1, 0, h - 1)
    inside &= ((c0 + 1 < w) | (fc == 0)) & ((r0 + 1 < h) | (fr == 0))
    flat = np.ascontiguousarray(array).ravel()  # one flat take per corner: faster than the 2-D fancy index
    top, bottom = r0c * w, r1c * w
    v00, v01 = flat.take(top + c0c), flat.take(top + c1c)
    v10, v11 = flat.take(bottom + c0c), flat.take(bottom + c1c)
    with np.errstate(invalid="ignore"):
        v01 = np.where(fc == 0, v00, v01)
        v10 = np.where(fr == 0, v00, v10)
        v11 = np.where((fc == 0) | (fr == 0), np.where(fc == 0, v10, v01), v11)
        out = (v00 * (1 - fc) * (1 - fr) + v01 * fc * (1 - fr) + v10 * (1 - fc) * fr + v11 * fc * fr)
    return np.where(inside, out, np.nan)


class ShiftSampler:
    """Fast bilinear values of array(r - drow, c - dcol) at fixed integer cells for many constant shifts.

    The fast path of :func:`sample_bilinear` for the Nuth & Kääb iteration (checked against it in the tests):
    the array is padded with NaN once, so each shift is one index offset and four gathers.
    """

    def __init__(self, array: FloatArray, rows: NDArray[np.int64], cols: NDArray[np.int64],
                 margin: int = 16) -> None:
        self._array = array
        self._rows, self._cols = rows, cols
        self._pad(margin)

    def at(self, rows: NDArray[np.int64], cols: NDArray[np.int64]) -> ShiftSampler:
        """A sampler of the same array at other cells, sharing this one's padded copy (no new padding)."""
        other = copy.copy(self)
        other._rows, other._cols = rows, cols
        other._base = (rows + self.margin) * self._width + (cols + self.margin)
        return other

    def _pad(self, margin: int) -> None:
        self.margin = margin
        self._padded = np.pad(self._array.astype(np.float64, copy=False), margin, constant_values=np.nan)
        self._width = self._padded.shape[1]
        self._flat = self._padded.ravel()
        self._base = (self._rows + margin) * self._width + (self._cols + margin)

    def __call__(self, dcol: float, drow: float) -> FloatArray:
        """Samples for one shift; NaN outside the grid or next to NaN."""
        fl_r, fl_c = math.floor(-drow), math.floor(-dcol)
        if max(abs(fl_r), abs(fl_c)) + 2 > self.margin:
            self._pad(max(abs(fl_r), abs(fl_c)) * 2 + 2)
        fr, fc = -drow - fl_r, -dcol - fl_c
        idx = self._base + (fl_r * self._width + fl_c)
        out = np.zeros(idx.shape)
        w = self._width
        for offset, weight in ((0, (1 - fr) * (1 - fc)), (1, (1 - fr) * fc), (w, fr * (1 - fc)),
                               (w + 1, fr * fc)):
            if weight > 0.0:  # a zero-weight neighbour must not spread its NaN
                out += weight * self._flat[idx + offset]
        return out
