"""Binary PLY point clouds (x y z double, red green blue uchar, precision float) and a reader for them.

The format version sits in the header as ``comment slopewatch_format <name> <version>``; CloudCompare and
MeshLab ignore comments. A file written by a newer slopewatch is refused by read_ply.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from shared.errors import FormatError
from shared.fsutil import atomic_writer
from shared.versions import check_version

FORMAT_VERSION = 1
POINTS_FORMAT = "pointcloud"
MESH_FORMAT = "mesh"

_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
              "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
              "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8"}


@dataclass(frozen=True)
class PlyData:
    """What read_ply found: element arrays by name, comments, the slopewatch format name and version."""

    elements: dict[str, NDArray[np.void]]
    faces: NDArray[np.int32] | None
    comments: list[str]
    format_name: str | None
    format_version: int | None


def point_dtype() -> np.dtype[np.void]:
    """Vertex record of the point cloud."""
    return np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"), ("green", "u1"),
                     ("blue", "u1"), ("precision", "<f4")])


def _header(kind: str, vertex_dtype: np.dtype[np.void], n_vertex: int, n_face: int | None,
            comments: list[str]) -> bytes:
    names = {v: k for k, v in reversed(list(_PLY_TYPES.items())) if not k[-1].isdigit()}
    lines = ["ply", "format binary_little_endian 1.0", f"comment slopewatch_format {kind} {FORMAT_VERSION}"]
    lines += [f"comment {c}" for c in comments]
    lines.append(f"element vertex {n_vertex}")
    for name in vertex_dtype.names or ():
        code = vertex_dtype[name].str.lstrip("<|>")
        lines.append(f"property {names[code]} {name}")
    if n_face is not None:
        lines += [f"element face {n_face}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


CHUNK_POINTS = 1 << 20  # records packed and written at a time (31 MB), not a second copy of the whole cloud


def write_points_ply(path: str | Path, xyz_m: NDArray[np.float64], rgb: NDArray[np.uint8],
                     precision_m: NDArray[np.floating], comments: list[str] | None = None) -> None:
    """Write a binary PLY point cloud atomically (precision: 1-sigma, metres), CHUNK_POINTS records at a time."""
    n = len(xyz_m)
    if not (len(rgb) == n and len(precision_m) == n):
        raise ValueError("xyz, rgb and precision must have one row per point")
    dtype = point_dtype()
    buf = np.empty(min(n, CHUNK_POINTS), dtype)
    with atomic_writer(path) as fh:
        fh.write(_header(POINTS_FORMAT, dtype, n, None, comments or []))
        for a in range(0, n, CHUNK_POINTS):
            b = min(n, a + CHUNK_POINTS)
            rec = buf[:b - a]
            rec["x"], rec["y"], rec["z"] = xyz_m[a:b, 0], xyz_m[a:b, 1], xyz_m[a:b, 2]
            rec["red"], rec["green"], rec["blue"] = rgb[a:b, 0], rgb[a:b, 1], rgb[a:b, 2]
            rec["precision"] = precision_m[a:b]
            fh.write(rec.data)  # the record buffer itself, no bytes copy


def write_mesh_ply(path: str | Path, vertices_m: NDArray[np.float64], rgb: NDArray[np.uint8],
                   faces: NDArray[np.int32], comments: list[str] | None = None) -> None:
    """Write a binary PLY triangle mesh (vertex xyz double + colour, faces as uchar-int lists) atomically."""
    dtype = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    rec = np.empty(len(vertices_m), dtype)
    rec["x"], rec["y"], rec["z"] = vertices_m[:, 0], vertices_m[:, 1], vertices_m[:, 2]
    rec["red"], rec["green"], rec["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    face_rec = np.empty(len(faces), np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    face_rec["n"] = 3
    face_rec["i"] = faces
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices_m)):
        raise ValueError("a face refers to a vertex that does not exist")
    with atomic_writer(path) as fh:
        fh.write(_header(MESH_FORMAT, dtype, len(rec), len(faces), comments or []))
        fh.write(rec.data)
        fh.write(face_rec.data)


def read_ply(path: str | Path) -> PlyData:
    """Read a binary little-endian PLY (vertex element, optional triangle face lists); refuse newer versions."""
    source = str(path)
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise FormatError(source, "header", "not a PLY file (no 'ply' magic or no end_header)")
    header = data[:end].decode("ascii", errors="replace").splitlines()
    offset = end + len(b"end_header\n")
    if "format binary_little_endian 1.0" not in header:
        raise FormatError(source, "format", "only binary_little_endian 1.0 PLY is read here")
    comments: list[str] = []
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    fmt_name: str | None = None
    fmt_version: int | None = None
    for line in header[1:]:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "comment":
            text = line[len("comment "):]
            comments.append(text)
            if len(parts) == 4 and parts[1] == "slopewatch_format":
                fmt_name = parts[2]
                try:
                    fmt_version = int(parts[3])
                except ValueError as exc:
                    raise FormatError(source, "slopewatch_format", f"version {parts[3]!r}") from exc
        elif parts[0] == "element":
            elements.append((parts[1], int(parts[2]), []))
        elif parts[0] == "property" and elements:
            if parts[1] == "list":
                elements[-1][2].append(("list", f"{parts[2]} {parts[3]}"))
            else:
                elements[-1][2].append((parts[2], parts[1]))
    if fmt_version is not None:
        check_version(fmt_version, source, FORMAT_VERSION, field="slopewatch_format")
    out: dict[str, NDArray[np.void]] = {}
    faces: NDArray[np.int32] | None = None
    for name, count, props in elements:
        if props and props[0][0] == "list":
            count_t, index_t = props[0][1].split()
            dt = np.dtype([("n", _PLY_TYPES[count_t]), ("i", "<" + _PLY_TYPES[index_t], (3,))])
            rec = np.frombuffer(data, dt, count=count, offset=offset)
            if count and not (rec["n"] == 3).all():
                raise FormatError(source, name, "only triangle faces are read here")
            faces = rec["i"].astype(np.int32)
            offset += dt.itemsize * count
            continue
        dt = np.dtype([(p, "<" + _PLY_TYPES[t]) for p, t in props])
        if len(data) < offset + dt.itemsize * count:
            raise FormatError(source, name, "file is truncated")
        out[name] = np.frombuffer(data, dt, count=count, offset=offset).copy()
        offset += dt.itemsize * count
    return PlyData(out, faces, comments, fmt_name, fmt_version)
