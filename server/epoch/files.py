"""File I/O of the epoch service and the pipeline commands: pictures, masks, site cameras, sidecars."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from server.epoch.refusals import EpochRefused
from shared.config.loader import load_config
from shared.config.site import CameraSection, SiteConfig
from shared.errors import SlopewatchError
from shared.fsutil import atomic_write_bytes
from shared.geometry.camera import CameraModel
from shared.wire import CaptureSidecar, load_sidecar, sidecar_name


def read_image(path: str | Path, what: str = "image", gray: bool = False) -> NDArray[np.uint8]:
    """Read an 8-bit image (colour kept unless gray); a clear error for missing or corrupt files."""
    p = Path(path)
    if not p.is_file():
        raise SlopewatchError(f"{what} {p}: no such file")
    data = np.fromfile(p, dtype=np.uint8)
    flags = cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR
    img = cv2.imdecode(data, flags) if data.size else None
    if img is None:
        raise SlopewatchError(f"{what} {p}: not a readable image (corrupt or unsupported format)")
    if img.dtype != np.uint8:
        raise SlopewatchError(f"{what} {p}: expected 8-bit pixels, got {img.dtype}")
    out: NDArray[np.uint8] = np.asarray(img, dtype=np.uint8)
    return out


def load_site_camera(site_path: str | Path, name: str) -> tuple[SiteConfig, CameraSection]:
    """The site configuration and one of its cameras by key."""
    site = load_config(site_path, SiteConfig)
    if name not in site.cameras:
        raise SlopewatchError(f"{site_path}: camera '{name}' is not one of {sorted(site.cameras)}")
    return site, site.cameras[name]


def camera_model_of(section: CameraSection) -> CameraModel:
    """Interior orientation of a site.toml camera section."""
    return CameraModel(section.width_px, section.height_px, section.fx_px, section.fy_px, section.cx_px,
                       section.cy_px, section.k1, section.k2, section.p1, section.p2, section.k3)


def stable_mask_from_site(site: SiteConfig, camera: str) -> NDArray[np.uint8] | None:
    """Rasterise the site's stable-area polygons of one camera (None when it has none)."""
    polys = [p for p in site.stable_areas if p.camera == camera]
    if not polys:
        return None
    sec = site.cameras[camera]
    mask = np.zeros((sec.height_px, sec.width_px), np.uint8)
    for poly in polys:
        pts = np.round(np.array(poly.vertices_px, float)).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(mask, [pts], 255)
    return mask


def write_image(path: str | Path, image: NDArray[np.uint8]) -> None:
    """Encode by the file suffix and write atomically."""
    p = Path(path)
    ok, buf = cv2.imencode(p.suffix or ".png", image)
    if not ok:
        raise SlopewatchError(f"{p}: cannot encode an image with suffix '{p.suffix}'")
    atomic_write_bytes(p, buf.tobytes())


def read_sidecar(image_path: str | Path) -> CaptureSidecar | None:
    """The capture sidecar beside an image (IMG.jpg.json), if there is one."""
    p = Path(image_path)
    side = p.with_name(sidecar_name(p.name))
    if not side.is_file():
        return None
    return load_sidecar(side.read_bytes(), str(side))


# EXIF tags that identify a camera body and lens: (IFD, tag) -> name; 0x8769 is the Exif sub-IFD
_EXIF_IDENTITY = {(0, 0x010F): "make", (0, 0x0110): "model", (0x8769, 0xA431): "body serial number",
                  (0x8769, 0xA434): "lens model", (0x8769, 0xA435): "lens serial number"}


def exif_identity(path: str | Path) -> dict[str, str]:
    """Camera make, model, body serial, lens model and serial from a picture's EXIF (what it has of them)."""
    try:
        from PIL import Image  # only EXIF is read here

        with Image.open(path) as im:
            exif = im.getexif()
            ifds = {0: exif, 0x8769: exif.get_ifd(0x8769)}
    except Exception:  # no or unreadable EXIF: nothing to compare
        return {}
    out = {}
    for (ifd, tag), name in _EXIF_IDENTITY.items():
        value = ifds[ifd].get(tag)
        if isinstance(value, bytes):
            value = value.decode("latin-1")
        if isinstance(value, str) and value.strip("\x00 "):
            out[name] = value.strip("\x00 ")
    return out


def check_same_camera(reference: str | Path, image: str | Path) -> None:
    """Refuse two pictures whose sidecars name different stations or cameras, or whose EXIF differ."""
    a, b = read_sidecar(reference), read_sidecar(image)
    if a is not None and b is not None and (a.station_id, a.camera_id) != (b.station_id, b.camera_id):
        raise SlopewatchError(
            f"images of different cameras: reference {reference} is {a.station_id}/{a.camera_id}, "
            f"image {image} is {b.station_id}/{b.camera_id} (from their sidecars)")
    ea, eb = exif_identity(reference), exif_identity(image)
    for name in (n for n in _EXIF_IDENTITY.values() if n in ea and n in eb and ea[n] != eb[n]):
        raise SlopewatchError(f"images of different cameras: reference {reference} has {name} '{ea[name]}', "
                              f"image {image} has '{eb[name]}' (EXIF)")


def read_picture(path: str | Path, what: str = "picture") -> NDArray[np.uint8]:
    """An epoch's picture in colour: a missing file is a fault, one that does not decode is a refusal."""
    p = Path(path)
    if not p.is_file():
        raise SlopewatchError(f"{what} {p}: file does not exist")
    try:
        return read_image(p, what)
    except SlopewatchError as exc:
        raise EpochRefused(str(exc), "undecodable") from None
