"""Picture checks: JPEG/PNG header dimensions and structure (cheap, first), then one full decode."""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

HEADER_SCAN_BYTES = 4 << 20
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_NO_LENGTH = {0x01, *range(0xD0, 0xD8)}
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class ImageRefused(ValueError):
    """The picture failed a structural check; the message says which."""


@dataclass(frozen=True)
class ImageHeader:
    """What the header promises: format and size."""

    media_type: str
    width_px: int
    height_px: int
    components: int


def jpeg_header(head: bytes, tail: bytes) -> ImageHeader:
    """Parse JPEG markers up to the start of scan; check the end-of-image marker at the tail.

    The frame size comes from the SOFn segment (ITU-T T.81 B.2.2); APPn segments (EXIF thumbnails) are
    skipped by their length, so an embedded preview cannot be mistaken for the main frame.
    """
    if not head.startswith(b"\xff\xd8"):
        raise ImageRefused("not a JPEG: no start-of-image marker")
    pos = 2
    frame: ImageHeader | None = None
    while True:
        if pos >= len(head):
            raise ImageRefused("truncated JPEG header: no start-of-scan marker")
        if head[pos] != 0xFF:
            raise ImageRefused(f"corrupt JPEG: expected a marker at byte {pos}")
        while pos < len(head) and head[pos] == 0xFF:
            pos += 1
        if pos >= len(head):
            raise ImageRefused("truncated JPEG header")
        marker = head[pos]
        pos += 1
        if marker in _NO_LENGTH:
            continue
        if marker == 0xD9:
            raise ImageRefused("corrupt JPEG: end-of-image before any scan")
        if pos + 2 > len(head):
            raise ImageRefused("truncated JPEG header")
        (length,) = struct.unpack(">H", head[pos:pos + 2])
        if length < 2:
            raise ImageRefused(f"corrupt JPEG: segment length {length} at byte {pos}")
        if marker in _SOF:
            if pos + 8 > len(head) or length < 8:
                raise ImageRefused("truncated JPEG frame header")
            precision, height, width, ncomp = struct.unpack(">BHHB", head[pos + 2:pos + 8])
            if frame is not None:
                raise ImageRefused("corrupt JPEG: two frame headers")
            if precision not in (8, 12, 16) or ncomp not in (1, 3, 4) or width == 0 or height == 0:
                raise ImageRefused(
                    f"corrupt JPEG frame header: precision {precision}, {width}x{height}, {ncomp} components"
                )
            if length != 8 + 3 * ncomp:
                raise ImageRefused(f"corrupt JPEG frame header: length {length} for {ncomp} components")
            frame = ImageHeader("image/jpeg", width, height, ncomp)
        if marker == 0xDA:
            if frame is None:
                raise ImageRefused("corrupt JPEG: scan before any frame header")
            break
        pos += length
    if not tail.rstrip(b"\x00").endswith(b"\xff\xd9"):
        raise ImageRefused("truncated JPEG: no end-of-image marker")
    return frame


def png_header(head: bytes, tail: bytes) -> ImageHeader:
    """Parse the PNG signature and IHDR; check the IEND chunk at the tail."""
    if not head.startswith(_PNG_MAGIC) or head[12:16] != b"IHDR" or len(head) < 33:
        raise ImageRefused("not a PNG: bad signature or no IHDR")
    width, height, depth, colour = struct.unpack(">IIBB", head[16:26])
    if width == 0 or height == 0 or depth not in (1, 2, 4, 8, 16):
        raise ImageRefused(f"corrupt PNG header: {width}x{height}, depth {depth}")
    if not tail.endswith(b"IEND\xaeB`\x82"):
        raise ImageRefused("truncated PNG: no IEND chunk")
    return ImageHeader("image/png", width, height, {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}.get(colour, 0))


def read_header(path: Path, media_type: str) -> ImageHeader:
    """Read only the head and tail of a picture and parse its header."""
    with open(path, "rb") as handle:
        head = handle.read(HEADER_SCAN_BYTES)
        size = handle.seek(0, 2)
        handle.seek(max(0, size - 64))
        tail = handle.read(64)
    if media_type == "image/jpeg":
        return jpeg_header(head, tail)
    if media_type == "image/png":
        return png_header(head, tail)
    raise ImageRefused(f"unsupported media type {media_type}: the server ingests image/jpeg and image/png")


def decode_check(path: Path, media_type: str) -> None:
    """Decode the whole picture once and refuse it when the decoder reports any damage.

    JPEG: libjpeg-turbo (simplejpeg) in strict mode, so that its recoverable warnings ("Corrupt JPEG data:
    premature end of data segment", "extraneous bytes before marker", bad Huffman codes) are errors: a
    lenient decoder (Pillow, OpenCV) fills damaged blocks with grey and says nothing. No checksum protects
    the entropy-coded data, so a flip that still decodes to valid codes cannot be seen; the sha256 in the
    sidecar covers the way from the box, this covers what the camera wrote. PNG: every chunk CRC and the
    zlib stream (Pillow).
    """
    data = path.read_bytes()
    if media_type == "image/jpeg":
        decode_jpeg_strict(data)
        return
    if media_type == "image/png":
        import io

        from PIL import Image

        try:
            with Image.open(io.BytesIO(data)) as image:
                image.load()
        except (OSError, SyntaxError, ValueError) as exc:
            raise ImageRefused(f"PNG data does not decode cleanly: {exc}") from None
        return
    raise ImageRefused(f"unsupported media type {media_type}: the server ingests image/jpeg and image/png")


def decode_jpeg_strict(data: bytes, reduction: int = 8) -> NDArray[np.uint8]:
    """The JPEG as a grey array at 1/reduction size, every entropy-coded block read; ImageRefused on any damage.

    A reduced decode (libjpeg-turbo's scaled IDCT) still Huffman-decodes every coefficient, so it finds the
    same damage as a full one in half the time (0.045 s for 21 MP here).
    """
    import simplejpeg

    try:
        image: NDArray[np.uint8] = simplejpeg.decode_jpeg(data, colorspace="GRAY", strict=True,
                                                          min_factor=reduction, min_height=1, min_width=1)
        return image
    except ValueError as exc:
        raise ImageRefused(f"JPEG data does not decode cleanly: {exc}") from None
