"""The twin camera (the demo's camera): pictures from the digital twin instead of a DSLR.

Preferred source: `shared.twin.api.render_capture(twin_dir, camera_key, when_utc)`, imported lazily inside a
long-lived worker process (numpy/cv2 never load in the daemon itself; the worker keeps the twin's scene
cache between shots). Every shot still has a hard timeout: on silence the worker is killed and restarted.
Fallback when the twin API cannot be imported (a station-only install): replay pictures already rendered by
`slopewatch twin render` under twin_dir whose path names the camera key (epochs/NNN/<key>.jpg), in order.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import shutil
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from shared.config.station import TwinCamera as TwinConfig
from shared.log import get_logger
from shared.twin.democlock import demo_epoch
from shared.wire import Exposure
from station.hardware.camera.base import Camera, CameraFault, CaptureInfo, die_with_parent, jpeg_size

log = get_logger("station.camera.twin")

_MEDIA = {".jpg": ("image/jpeg", "jpg"), ".jpeg": ("image/jpeg", "jpg"), ".png": ("image/png", "png")}


def twin_api_available() -> bool:
    """True when shared.twin.api and its numpy stack can be imported (checked in a child, not here)."""
    import importlib.util

    try:
        return importlib.util.find_spec("shared.twin.api") is not None and \
            importlib.util.find_spec("numpy") is not None
    except (ImportError, ValueError):
        return False


def _worker(conn: Any, twin_dir: str, camera: str, epoch_every_s: float | None,
            zero: datetime | None = None) -> None:
    """Child process: render on request until the pipe closes."""
    import importlib

    die_with_parent()

    api = importlib.import_module("shared.twin.api")  # numpy, cv2 load only here
    epochs = api.load_twin_config(twin_dir).epochs

    while True:
        try:
            request = conn.recv()
        except EOFError:
            return
        if request is None:
            return
        when_iso, out_path = request
        try:
            when = datetime.fromisoformat(when_iso)
            target: Any = when if epoch_every_s is None else demo_epoch(when, epoch_every_s, epochs, zero)
            cap = api.render_capture(twin_dir, camera, target)
            with open(out_path, "wb") as handle:
                handle.write(cap.jpeg)
            side = cap.sidecar
            conn.send(("ok", {"width_px": side.image.width_px, "height_px": side.image.height_px,
                              "media_type": side.image.media_type, "exposure": side.exposure.model_dump()}))
        except Exception as exc:
            conn.send(("fault", f"{type(exc).__name__}: {exc}"))


class TwinCameraAdapter(Camera):
    """Renders (or replays rendered) twin pictures for one camera key."""

    def __init__(self, cfg: TwinConfig, station_id: str) -> None:
        self.cfg = cfg
        self.camera_id = cfg.camera_id
        self.station_id = station_id
        self.shots = 0
        self._proc: Any = None
        self._conn: Any = None

    def rendered(self) -> list[Path]:
        """Pre-rendered pictures of this camera under twin_dir, in name order."""
        root = Path(self.cfg.twin_dir)
        key = self.cfg.camera.lower()
        return sorted(p for p in root.rglob("*") if p.suffix.lower() in _MEDIA and p.is_file()
                      and key in p.relative_to(root).as_posix().lower())

    def _start(self) -> None:
        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe()
        self._proc = ctx.Process(target=_worker, args=(child, self.cfg.twin_dir, self.cfg.camera,
                                                       self.cfg.epoch_every_s, self.cfg.epoch_zero_utc), daemon=True)
        self._proc.start()
        child.close()
        self._conn = parent

    def _kill(self) -> None:
        if self._proc is not None:
            self._proc.kill()
            self._proc.join(5)
        if self._conn is not None:
            self._conn.close()
        self._proc = self._conn = None

    def capture(self, out_path: Path) -> CaptureInfo:
        """One twin picture."""
        if not Path(self.cfg.twin_dir).is_dir():
            raise CameraFault("not_found", f"twin_dir {self.cfg.twin_dir} does not exist")
        if twin_api_available() and (Path(self.cfg.twin_dir) / "twin.json").exists():
            return self._render(out_path)
        return self._replay(out_path)

    def _render(self, out_path: Path) -> CaptureInfo:
        if self._proc is None or not self._proc.is_alive():
            self._start()
        try:
            self._conn.send((datetime.now(UTC).isoformat(), str(out_path)))
            if not self._conn.poll(self.cfg.capture_timeout_s):
                self._kill()
                raise CameraFault("timeout", f"twin render gave no answer within {self.cfg.capture_timeout_s:g} s")
            answer = self._conn.recv()
        except (EOFError, OSError) as exc:
            self._kill()
            raise CameraFault("unknown", f"twin worker died: {exc}") from None
        if answer[0] != "ok":
            raise CameraFault("camera_error", answer[1])
        got = answer[1]
        return CaptureInfo(got["width_px"], got["height_px"], got["media_type"], "jpg",
                           Exposure(**got["exposure"]))

    def _replay(self, out_path: Path) -> CaptureInfo:
        pictures = self.rendered()
        if not pictures:
            raise CameraFault("not_found", f"no rendered pictures for camera '{self.cfg.camera}' in "
                                           f"{self.cfg.twin_dir}")
        source = pictures[self.shots % len(pictures)]
        self.shots += 1
        shutil.copyfile(source, out_path)
        media, ext = _MEDIA[source.suffix.lower()]
        size = jpeg_size(out_path) if ext == "jpg" else None
        width, height = size or (1, 1)
        return CaptureInfo(width, height, media, ext,
                           Exposure(iso=100, aperture_f=8.0, shutter_s=0.004, focal_length_mm=50.0))

    def close(self) -> None:
        """Stop the render worker."""
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.send(None)
        self._kill()
