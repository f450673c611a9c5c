"""Portable Float Map (PFM), the Middlebury disparity format: encode/decode bytes, read/write files.

Layout: a text header ``Pf`` (one channel) or ``PF`` (three), then ``W H``, then a scale whose sign gives the
byte order (negative = little-endian, positive = big-endian) and whose magnitude is a scale factor, then
float32 samples row by row from the BOTTOM row of the image to the top. Middlebury marks invalid disparities
with +inf. PFM is a fixed external format with no version field: the disparity command writes a JSON
sidecar with the format version and the matching parameters beside it.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from shared.errors import FormatError
from shared.fsutil import atomic_write_bytes

_HEADER = re.compile(rb"\A(P[Ff])\s+(\d+)\s+(\d+)\s+([-+0-9.eE]+)\s")


def encode_pfm(image: NDArray[np.floating], little_endian: bool = True) -> bytes:
    """Encode an (H, W) or (H, W, 3) float image as PFM bytes (top row of the array is the top of the image)."""
    arr = np.asarray(image, dtype=np.float32)
    if arr.ndim == 2:
        kind = b"Pf"
    elif arr.ndim == 3 and arr.shape[2] == 3:
        kind = b"PF"
    else:
        raise ValueError(f"PFM holds (H, W) or (H, W, 3) images, not shape {arr.shape}")
    h, w = arr.shape[:2]
    scale = b"-1.0" if little_endian else b"1.0"
    dtype = np.dtype("<f4") if little_endian else np.dtype(">f4")
    body = np.ascontiguousarray(arr[::-1]).astype(dtype, copy=False).tobytes()
    return kind + b"\n" + f"{w} {h}".encode() + b"\n" + scale + b"\n" + body


def decode_pfm(data: bytes, source: str = "PFM") -> NDArray[np.float32]:
    """Decode PFM bytes into a native-endian float32 (H, W) or (H, W, 3) array, top row first."""
    match = _HEADER.match(data)
    if match is None:
        raise FormatError(source, "header", "not a PFM file (expected 'Pf' or 'PF', width, height, scale)")
    kind, w_txt, h_txt, scale_txt = match.groups()
    width, height = int(w_txt), int(h_txt)
    try:
        scale = float(scale_txt)
    except ValueError as exc:
        raise FormatError(source, "scale", f"not a number: {scale_txt!r}") from exc
    if scale == 0.0 or width <= 0 or height <= 0:
        raise FormatError(source, "header", f"bad size {width}x{height} or scale {scale}")
    channels = 3 if kind == b"PF" else 1
    count = width * height * channels
    start = match.end()
    if len(data) - start < 4 * count:
        raise FormatError(source, "data", f"truncated: {len(data) - start} bytes for {count} float32 samples")
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    flat = np.frombuffer(data, dtype=dtype, count=count, offset=start).astype(np.float32)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(flat.reshape(shape)[::-1])


def write_pfm(path: str | Path, image: NDArray[np.floating]) -> None:
    """Write a PFM file atomically (little-endian)."""
    atomic_write_bytes(path, encode_pfm(image))


def read_pfm(path: str | Path) -> NDArray[np.float32]:
    """Read a PFM file."""
    return decode_pfm(Path(path).read_bytes(), source=str(path))
