"""A fault-injecting fake camera: deterministic pseudo-JPEG bytes, scripted hangs, busy and I/O errors."""

from __future__ import annotations

import os
import random
import time
import zlib
from pathlib import Path
from typing import Any

from shared.config.station import FakeCamera as FakeCameraConfig
from shared.wire import Exposure
from station.hardware.camera.base import Camera, CameraFault, CaptureInfo, run_in_child

_FAULT_MESSAGES = {"busy": ("busy", -110), "io": ("io", -7), "usb": ("usb", -53), "not_found": ("not_found", -105)}


def fake_jpeg(width: int, height: int, size: int, seed: int) -> bytes:
    """A byte string that starts like a JPEG (with a SOF0 giving width and height) and ends with EOI."""
    sof = b"\xff\xc0\x00\x11\x08" + height.to_bytes(2, "big") + width.to_bytes(2, "big") + b"\x03" + b"\x00" * 9
    head = b"\xff\xd8" + sof + b"\xff\xda\x00\x02"
    body = random.Random(seed).randbytes(max(0, size - len(head) - 2))
    return head + body + b"\xff\xd9"


def _shot(cfg: FakeCameraConfig, out_path: str, outcome: str, seed: int) -> dict[str, Any]:
    if outcome == "hang":
        with open(out_path + ".hang-pid", "w") as marker:  # lets fault tests find the hung process
            marker.write(str(os.getpid()))
        time.sleep(cfg.hang_s)
    if outcome in _FAULT_MESSAGES:
        kind, code = _FAULT_MESSAGES[outcome]
        raise CameraFault(kind, f"injected {outcome}", code)  # type: ignore[arg-type]
    with open(out_path, "wb") as handle:
        handle.write(fake_jpeg(cfg.width_px, cfg.height_px, cfg.image_bytes, seed))
    return {"width_px": cfg.width_px, "height_px": cfg.height_px}


class FakeCamera(Camera):
    """Plays the configured fault script, then succeeds; every shot runs in a child with a hard timeout."""

    def __init__(self, cfg: FakeCameraConfig, in_process: bool = False) -> None:
        self.cfg = cfg
        self.camera_id = cfg.camera_id
        self.shots = 0
        self.resets: list[str] = []
        self.in_process = in_process

    def capture(self, out_path: Path) -> CaptureInfo:
        """One shot following the fault script."""
        outcome = self.cfg.faults[self.shots] if self.shots < len(self.cfg.faults) else "ok"
        # the bytes depend on the seed and the capture's file name, so every capture differs
        seed = self.cfg.seed * 1_000_003 + zlib.crc32(out_path.name.encode())
        self.shots += 1
        args = (self.cfg, str(out_path), outcome, seed)
        result = _shot(*args) if self.in_process else run_in_child(_shot, args, self.cfg.capture_timeout_s)
        return CaptureInfo(result["width_px"], result["height_px"], "image/jpeg", "jpg",
                           Exposure(iso=100, aperture_f=8.0, shutter_s=0.004, focal_length_mm=50.0))

    def usb_reset(self) -> bool:
        """Record the reset (nothing to reset)."""
        self.resets.append("usb_reset")
        return True

    def power_cycle(self) -> bool:
        """Record the power cycle."""
        self.resets.append("power_cycle")
        return True
