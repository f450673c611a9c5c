"""The twin camera (the demo's camera): pictures from the digital twin instead of a DSLR.

Two sources, tried in order:
1. the twin's render API, imported lazily (numpy/cv2 never load in a field station):
   `shared.twin.render.render_capture(twin_dir, camera, when_utc, out_path) -> dict(width_px, height_px)`,
   run in a child process with the hard timeout like every other shot;
2. pictures already rendered by `slopewatch twin render` under twin_dir whose path names the camera key
   (e.g. twin_dir/left/epoch-0003.jpg or twin_dir/images/left-0003.png); successive shots walk through
   them in name order and wrap around.
"""

from __future__ import annotations

import importlib
import shutil
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from shared.config.station import TwinCamera as TwinConfig
from shared.wire import Exposure
from station.hardware.camera.base import Camera, CameraFault, CaptureInfo, jpeg_size, run_in_child

_MEDIA = {".jpg": ("image/jpeg", "jpg"), ".jpeg": ("image/jpeg", "jpg"), ".png": ("image/png", "png"),
          ".tif": ("image/tiff", "tif"), ".tiff": ("image/tiff", "tif")}


def _api() -> Any | None:
    try:
        module = importlib.import_module("shared.twin.render")
    except ImportError:
        return None
    return getattr(module, "render_capture", None)


def _render_child(twin_dir: str, camera: str, when_iso: str, out_path: str) -> dict[str, Any]:
    render = _api()
    if render is None:
        raise CameraFault("not_found", "shared.twin.render.render_capture is not available")
    result: dict[str, Any] = dict(render(twin_dir, camera, datetime.fromisoformat(when_iso), out_path))
    return result


def _png_size(path: Path) -> tuple[int, int] | None:
    with open(path, "rb") as handle:
        head = handle.read(24)
    if head[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


class TwinCameraAdapter(Camera):
    """Renders (or replays rendered) twin pictures for one camera key."""

    def __init__(self, cfg: TwinConfig, station_id: str) -> None:
        self.cfg = cfg
        self.camera_id = cfg.camera_id
        self.station_id = station_id
        self.shots = 0

    def rendered(self) -> list[Path]:
        """Pre-rendered pictures of this camera under twin_dir, in name order."""
        root = Path(self.cfg.twin_dir)
        key = self.cfg.camera.lower()
        return sorted(p for p in root.rglob("*") if p.suffix.lower() in _MEDIA and p.is_file()
                      and key in p.relative_to(root).as_posix().lower())

    def capture(self, out_path: Path) -> CaptureInfo:
        """One twin picture."""
        if not Path(self.cfg.twin_dir).is_dir():
            raise CameraFault("not_found", f"twin_dir {self.cfg.twin_dir} does not exist")
        exposure = Exposure(iso=100, aperture_f=8.0, shutter_s=0.004, focal_length_mm=50.0)
        if _api() is not None:
            when = datetime.now(UTC).isoformat()
            got = run_in_child(_render_child, (self.cfg.twin_dir, self.cfg.camera, when, str(out_path)),
                               self.cfg.capture_timeout_s)
            media, ext = _MEDIA.get(Path(got.get("file_name", "x.png")).suffix.lower(), ("image/png", "png"))
            return CaptureInfo(int(got["width_px"]), int(got["height_px"]), got.get("media_type", media),
                               got.get("extension", ext), exposure)
        pictures = self.rendered()
        if not pictures:
            raise CameraFault("not_found", f"no rendered pictures for camera '{self.cfg.camera}' in "
                                           f"{self.cfg.twin_dir}")
        source = pictures[self.shots % len(pictures)]
        self.shots += 1
        shutil.copyfile(source, out_path)
        media, ext = _MEDIA[source.suffix.lower()]
        size = jpeg_size(out_path) if ext == "jpg" else _png_size(out_path) if ext == "png" else None
        width, height = size or (1, 1)
        return CaptureInfo(width, height, media, ext, exposure)
