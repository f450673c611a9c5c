"""Point cloud as text, one point a line ``x y z r g b`` (the seed's .txt DSM), with a version sidecar.

The text itself stays bare so that every reader (CloudCompare, spreadsheets) takes it as is; the format
version sits beside it in ``<name>.json``.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from shared.errors import FormatError
from shared.fsutil import atomic_write_text, atomic_writer

FORMAT_NAME = "slopewatch-pointcloud-txt"
FORMAT_VERSION = 1


def sidecar_path(path: str | Path) -> Path:
    """Where the version sidecar of a text cloud lives."""
    p = Path(path)
    return p.with_name(p.name + ".json")


def write_points_txt(path: str | Path, xyz_m: NDArray[np.float64], rgb: NDArray[np.uint8],
                     crs_epsg: int | None = None, chunk: int = 200_000) -> None:
    """Write x y z (millimetre resolution) r g b lines atomically, then the sidecar."""
    with atomic_writer(path) as fh:
        for start in range(0, len(xyz_m), chunk):
            buf = io.StringIO()
            block = np.column_stack([xyz_m[start:start + chunk], rgb[start:start + chunk].astype(np.float64)])
            np.savetxt(buf, block, fmt=["%.3f", "%.3f", "%.3f", "%d", "%d", "%d"])
            fh.write(buf.getvalue().encode("ascii"))
    meta = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "columns": ["x", "y", "z", "r", "g", "b"],
            "units": "metres", "crs_epsg": crs_epsg, "points": len(xyz_m)}
    atomic_write_text(sidecar_path(path), json.dumps(meta, indent=2) + "\n")


def read_points_txt(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.uint8]]:
    """Read a text cloud back (checking its sidecar's version when there is one)."""
    side = sidecar_path(path)
    if side.exists():
        meta = json.loads(side.read_text())
        version = meta.get("format_version")
        if not isinstance(version, int) or version > FORMAT_VERSION:
            raise FormatError(str(side), "format_version", f"{version!r} is not a version this reader knows")
    data = np.loadtxt(path, ndmin=2)
    if data.size == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    if data.shape[1] != 6:
        raise FormatError(str(path), "columns", f"expected 6 columns x y z r g b, found {data.shape[1]}")
    return data[:, :3], data[:, 3:].astype(np.uint8)
