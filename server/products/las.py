"""Point clouds as LAS 1.4 (point format 7: xyz, RGB, GPS time) with a precision extra dimension and the CRS.

The CRS is written as an OGC WKT VLR (LAS 1.4's way, from the site's EPSG code via rasterio's PROJ). The
format version is a VLR (user_id ``slopewatch``, record_id 1, data = the version as ASCII) and is repeated
in the header's generating-software field; read_las refuses newer versions.
"""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
from laspy.vlrs.known import WktCoordinateSystemVlr
from numpy.typing import NDArray
from rasterio.crs import CRS

from shared.errors import FormatError
from shared.fsutil import atomic_writer
from shared.versions import check_version

FORMAT_VERSION = 1
VLR_USER = "slopewatch"
VLR_RECORD = 1


CHUNK_POINTS = 1 << 20  # points packed and written at a time: the buffers stay ~40 MB whatever the cloud's size


def write_points_las(path: str | Path, xyz_m: NDArray[np.float64], rgb: NDArray[np.uint8],
                     precision_m: NDArray[np.floating], crs_epsg: int | None, resolution_m: float = 0.001) -> None:
    """Write a LAS file atomically (coordinates stored at resolution_m; colour scaled to 16 bits).

    The points are packed into laspy's record chunk by chunk (laspy's own scaling: round((x - offset) / scale))
    and streamed through its writer, which grows the header's bounds and counts over the chunks: the same
    bytes as one LasData of the whole cloud, without a second copy of it or laspy's growing of an empty record.
    """
    n = len(xyz_m)
    if not (len(rgb) == n and len(precision_m) == n):
        raise ValueError("xyz, rgb and precision must have one row per point")
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.add_extra_dim(laspy.ExtraBytesParams(name="precision", type=np.float32,
                                                description="1-sigma along ray, m"))
    header.generating_software = f"slopewatch pointcloud v{FORMAT_VERSION}"
    # column by column: the same minima as xyz_m.min(axis=0), several times faster on an (N, 3) array
    mins = np.array([xyz_m[:, i].min() for i in range(3)]) if n else np.zeros(3)
    header.offsets = np.floor(mins)
    header.scales = np.array([resolution_m] * 3)
    header.vlrs.append(laspy.VLR(user_id=VLR_USER, record_id=VLR_RECORD, description="format_version",
                                 record_data=str(FORMAT_VERSION).encode("ascii")))
    if crs_epsg is not None:
        wkt = CRS.from_epsg(crs_epsg).to_wkt()
        header.vlrs.append(WktCoordinateSystemVlr(wkt))
        header.global_encoding.wkt = True
    scale16 = np.uint16(257)
    offsets, scales = header.offsets, header.scales
    if n:
        maxs = np.array([xyz_m[:, i].max() for i in range(3)])
        top = np.iinfo(np.int32).max * scales + offsets
        if not (np.isfinite(maxs).all() and np.isfinite(mins).all() and (maxs <= top).all()):
            raise ValueError(f"{path}: coordinates up to {maxs.tolist()} m do not fit a LAS file at {resolution_m} m "
                             f"resolution from the offset {offsets.tolist()} (or are not finite)")
    with atomic_writer(path) as fh, laspy.LasWriter(fh, header, do_compress=False, closefd=False) as writer:
        for a in range(0, n, CHUNK_POINTS):
            b = min(n, a + CHUNK_POINTS)
            rec = laspy.PackedPointRecord.zeros(b - a, writer.header.point_format)
            for i, name in enumerate("XYZ"):
                rec.array[name] = np.round((xyz_m[a:b, i] - offsets[i]) / scales[i])
            for i, name in enumerate(("red", "green", "blue")):
                rec.array[name] = rgb[a:b, i].astype(np.uint16) * scale16
            rec.array["precision"] = np.asarray(precision_m[a:b], np.float32)
            writer.write_points(rec)
        if n == 0:
            writer.header.mins = writer.header.maxs = np.zeros(3)  # what LasData writes for an empty cloud


def read_las(path: str | Path) -> tuple[laspy.LasData, int | None]:
    """Read a LAS file and its EPSG code (None if it carries no CRS); refuse newer slopewatch versions."""
    las = laspy.read(str(path))
    for vlr in las.header.vlrs:
        if vlr.user_id == VLR_USER and vlr.record_id == VLR_RECORD:
            try:
                version = int(bytes(vlr.record_data).decode("ascii"))
            except ValueError as exc:
                raise FormatError(str(path), "format_version", "unreadable slopewatch VLR") from exc
            check_version(version, str(path), FORMAT_VERSION)
    epsg = None
    for vlr in las.header.vlrs:
        if isinstance(vlr, WktCoordinateSystemVlr):
            crs = CRS.from_wkt(vlr.string)
            epsg = crs.to_epsg()
    return las, epsg
