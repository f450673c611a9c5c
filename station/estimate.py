"""How many bytes the next picture will need in the spool: past shots first, else the configured quality."""

from __future__ import annotations

from collections.abc import Iterable

from shared.config.station import FakeCamera, Gphoto2Camera, TwinCamera

MB = 1_000_000
MARGIN = 1.1  # pictures of one scene vary by a few per cent with light and detail

# Typical file sizes of a 21-24 MP DSLR by gphoto2 image-format label (worst case of the usual bodies).
_RAW_BYTES = 32 * MB
_JPEG_BYTES = {"large fine": 12 * MB, "large normal": 6 * MB, "medium fine": 7 * MB, "medium normal": 4 * MB,
               "small fine": 4 * MB, "small normal": 2 * MB}
_JPEG_DEFAULT = 12 * MB
TWIN_BYTES = 6 * MB  # a rendered twin picture is a JPEG of the twin camera's size (a few MB)


def configured_shot_bytes(camera: Gphoto2Camera | TwinCamera | FakeCamera) -> int:
    """A first-shot estimate from the camera section alone (fake: its image_bytes; DSLR: its image_format)."""
    if isinstance(camera, FakeCamera):
        return camera.image_bytes
    if isinstance(camera, TwinCamera):
        return TWIN_BYTES
    label = " ".join(camera.image_format.lower().replace("+", " + ").split())
    raw = any(word in label for word in ("raw", "cr2", "cr3", "nef", "arw"))
    jpeg = next((size for name, size in _JPEG_BYTES.items() if name in label), None)
    if raw:
        return _RAW_BYTES + (jpeg or 0)
    return jpeg or _JPEG_DEFAULT


def estimate_shot_bytes(recent_sizes: Iterable[int], configured: int) -> int:
    """Bytes to admit the next shot with: the largest recent shot plus MARGIN, else the configured estimate."""
    sizes = [size for size in recent_sizes if size > 0]
    if sizes:
        return int(max(sizes) * MARGIN)
    return configured
