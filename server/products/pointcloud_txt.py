"""Point cloud as text, one point a line ``x y z r g b`` (the seed's .txt DSM), with a version sidecar.

The text itself stays bare so that every reader (CloudCompare, spreadsheets) takes it as is; the format
version sits beside it in ``<name>.json``. A vectorised numpy formatter writes the lines byte for byte as
``np.savetxt(fmt=["%.3f"] * 3 + ["%d"] * 3)`` would, with Python's "%.3f" settling the few near-ties of the rounding.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from shared.errors import FormatError
from shared.fsutil import atomic_write_text, atomic_writer
from shared.versions import document_version

FORMAT_NAME = "slopewatch-pointcloud-txt"
FORMAT_VERSION = 1

_TIE_TOLERANCE = 2.0 ** -51  # 4x the relative rounding error of |v| * 1000; only this close to a tie can rint err
_VECTOR_LIMIT_M = 1e15  # at and beyond this, millimetres could overflow int64: such blocks use Python's formatting
_POWERS_OF_TEN = 10 ** np.arange(19, dtype=np.int64)
_ZERO, _DOT, _MINUS, _SPACE, _NEWLINE = 48, 46, 45, 32, 10  # padding bytes stay 0 and are dropped at the end


def _digit_table(count: int, zero_padded: bool) -> NDArray[np.uint8]:
    """ASCII digits of 0..count-1 as a (3, count) table, right-aligned, 0 (dropped) or "0" in front."""
    table = np.zeros((3, count), np.uint8)
    for value in range(count):
        text = f"{value:03d}" if zero_padded else f"{value:d}"
        table[3 - len(text):, value] = np.frombuffer(text.encode("ascii"), np.uint8)
    return table


_RGB_DIGITS = _digit_table(256, zero_padded=False)
_DECIMAL_DIGITS = _digit_table(1000, zero_padded=True)


def sidecar_path(path: str | Path) -> Path:
    """Where the version sidecar of a text cloud lives."""
    p = Path(path)
    return p.with_name(p.name + ".json")


def _checked(xyz_m: NDArray[np.float64], rgb: NDArray[np.uint8]) -> tuple[NDArray[np.float64], NDArray[np.uint8]]:
    """The cloud as float64 and uint8 (n, 3) arrays, refusing non-finite points and colours outside 0..255."""
    xyz = np.asarray(xyz_m, dtype=np.float64)
    colours = np.asarray(rgb)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz_m must have shape (n, 3), not {xyz.shape}")
    if colours.shape != xyz.shape:
        raise ValueError(f"rgb must have the shape of xyz_m {xyz.shape}, not {colours.shape}")
    bad = int(np.count_nonzero(~np.isfinite(xyz).all(axis=1)))
    if bad:
        raise ValueError(f"{bad} of {len(xyz)} points have non-finite coordinates (NaN or inf); not writing the cloud")
    if colours.dtype != np.uint8:
        with np.errstate(invalid="ignore"):
            as_uint8 = colours.astype(np.uint8)
        if not np.array_equal(as_uint8, colours):
            raise ValueError("rgb must hold integers 0..255")
        colours = as_uint8
    return xyz, colours


def _millimetres(magnitude: NDArray[np.float64]) -> NDArray[np.int64]:
    """Non-negative metres as integer millimetres, rounded exactly as "%.3f" rounds (correctly, ties to even)."""
    scaled = magnitude * 1000.0
    nearest = np.rint(scaled)
    mm = nearest.astype(np.int64)
    # scaled is off the exact product by at most |scaled| * 2**-53, so rint can only differ from "%.3f" near a tie
    off_tie = np.abs(np.subtract(scaled, nearest, out=nearest), out=nearest)
    near_tie = off_tie >= np.subtract(0.5, np.multiply(scaled, _TIE_TOLERANCE, out=scaled), out=scaled)
    if near_tie.any():
        rows, cols = np.nonzero(near_tie)
        mm[rows, cols] = [int(f"{v:.3f}".replace(".", "")) for v in magnitude[rows, cols].tolist()]
    return mm


def _format_lines(xyz: NDArray[np.float64], rgb: NDArray[np.uint8]) -> bytes:
    """The block as ``x y z r g b`` lines, byte-identical to np.savetxt with "%.3f" x3 and "%d" x3."""
    n = len(xyz)
    if n == 0:
        return b""
    coords = np.ascontiguousarray(xyz.T)
    magnitude = np.abs(coords)
    if magnitude.max() >= _VECTOR_LIMIT_M:
        return "".join(f"{x:.3f} {y:.3f} {z:.3f} {r:d} {g:d} {b:d}\n"
                       for (x, y, z), (r, g, b) in zip(xyz.tolist(), rgb.tolist(), strict=True)).encode("ascii")
    mm = _millimetres(magnitude)
    units = mm // 1000
    decimals = mm - units * 1000
    most = [len(str(int(v))) for v in units.max(axis=1)]  # digits of the widest units part of each column
    least = [len(str(int(v))) for v in units.min(axis=1)]  # digits that every units part of the column has
    signed = [bool(np.signbit(row).any()) for row in coords]  # a sign slot only where needed: fewer runs to drop
    widths = [int(sign) + d + 4 for sign, d in zip(signed, most, strict=True)] + [3, 3, 3]  # ".ddd"; rgb 1-3 digits
    starts = np.concatenate([[0], np.cumsum(np.array(widths) + 1)]).tolist()  # a separator after every field
    out = np.zeros((starts[-1], n), np.uint8)  # one row per byte column of the lines, transposed at the end
    for col in range(3):
        end = starts[col] + widths[col]
        out[end - 3:end] = _DECIMAL_DIGITS.take(decimals[col], axis=1)
        out[end - 4] = _DOT
        rest = units[col].astype(np.int32) if most[col] < 10 else units[col]
        for k in range(most[col]):
            quotient = rest // 10
            digit = rest - quotient * 10 + _ZERO
            out[end - 5 - k] = digit if k < least[col] else np.where(rest > 0, digit, 0)  # no leading zeros
            rest = quotient
        if signed[col]:
            negative = np.flatnonzero(np.signbit(coords[col]))
            shown = np.maximum(np.searchsorted(_POWERS_OF_TEN, units[col, negative], side="right"), 1)
            out[end - 5 - shown, negative] = _MINUS
        out[end] = _SPACE
    for col in range(3):
        start = starts[3 + col]
        out[start:start + 3] = _RGB_DIGITS.take(rgb[:, col], axis=1)
        out[start + 3] = _SPACE
    out[-1] = _NEWLINE
    lines = np.ascontiguousarray(out.T)
    kept: NDArray[np.uint8] = lines[lines != 0]
    return kept.tobytes()


def write_points_txt(path: str | Path, xyz_m: NDArray[np.float64], rgb: NDArray[np.uint8],
                     crs_epsg: int | None = None, chunk: int = 200_000) -> None:
    """Write x y z (millimetre resolution) r g b lines atomically, then the sidecar."""
    xyz, colours = _checked(xyz_m, rgb)
    with atomic_writer(path) as fh:
        for start in range(0, len(xyz), chunk):
            fh.write(_format_lines(xyz[start:start + chunk], colours[start:start + chunk]))
    meta = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "columns": ["x", "y", "z", "r", "g", "b"],
            "units": "metres", "crs_epsg": crs_epsg, "points": len(xyz_m)}
    atomic_write_text(sidecar_path(path), json.dumps(meta, indent=2) + "\n")


def read_points_txt(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.uint8]]:
    """Read a text cloud back (checking its sidecar's version when there is one)."""
    side = sidecar_path(path)
    if side.exists():
        meta = json.loads(side.read_text())
        document_version(meta, str(side), FORMAT_VERSION)
    data = np.loadtxt(path, ndmin=2)
    if data.size == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    if data.shape[1] != 6:
        raise FormatError(str(path), "columns", f"expected 6 columns x y z r g b, found {data.shape[1]}")
    return data[:, :3], data[:, 3:].astype(np.uint8)
