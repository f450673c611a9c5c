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


def write_points_las(path: str | Path, xyz_m: NDArray[np.float64], rgb: NDArray[np.uint8],
                     precision_m: NDArray[np.floating], crs_epsg: int | None, resolution_m: float = 0.001) -> None:
    """Write a LAS file atomically (coordinates stored at resolution_m; colour scaled to 16 bits)."""
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.add_extra_dim(laspy.ExtraBytesParams(name="precision", type=np.float32,
                                                description="1-sigma along ray, m"))
    header.generating_software = f"slopewatch pointcloud v{FORMAT_VERSION}"
    mins = xyz_m.min(axis=0) if len(xyz_m) else np.zeros(3)
    header.offsets = np.floor(mins)
    header.scales = np.array([resolution_m] * 3)
    header.vlrs.append(laspy.VLR(user_id=VLR_USER, record_id=VLR_RECORD, description="format_version",
                                 record_data=str(FORMAT_VERSION).encode("ascii")))
    if crs_epsg is not None:
        wkt = CRS.from_epsg(crs_epsg).to_wkt()
        header.vlrs.append(WktCoordinateSystemVlr(wkt))
        header.global_encoding.wkt = True
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz_m[:, 0], xyz_m[:, 1], xyz_m[:, 2]
    scale16 = np.uint16(257)
    las.red = rgb[:, 0].astype(np.uint16) * scale16
    las.green = rgb[:, 1].astype(np.uint16) * scale16
    las.blue = rgb[:, 2].astype(np.uint16) * scale16
    las.precision = np.asarray(precision_m, np.float32)
    with atomic_writer(path) as fh:
        las.write(fh)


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
