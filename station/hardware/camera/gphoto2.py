"""The real DSLR through libgphoto2: settings from config, capture, download, delete from the card.

Each shot runs in a child process (hard timeout); libgphoto2 errors are mapped to fault kinds by code.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import subprocess
from pathlib import Path
from typing import Any

from shared.config.station import Gphoto2Camera as Gphoto2Config
from shared.log import get_logger
from shared.wire import Exposure
from station.hardware.camera.base import Camera, CameraFault, CaptureInfo, classify_gphoto2, jpeg_size, run_in_child

log = get_logger("station.camera.gphoto2")
USBDEVFS_RESET = 0x5514


def _set_choice(gp: Any, root: Any, names: tuple[str, ...], value: str) -> str | None:
    """Set the first widget found among names to value; return the value set, or None."""
    for name in names:
        try:
            widget = root.get_child_by_name(name)
        except gp.GPhoto2Error:
            continue
        widget.set_value(value)
        return value
    return None


def _shutter_label(seconds: float) -> str:
    return f"1/{round(1 / seconds)}" if seconds < 0.3 else f"{seconds:g}"


def _parse_shutter(label: str | None, fallback: float) -> float:
    if not label:
        return fallback
    try:
        if "/" in label:
            num, den = label.split("/")
            return float(num) / float(den)
        return float(label)
    except ValueError:
        return fallback


def _gphoto2_shot(cfg: Gphoto2Config, out_path: str) -> dict[str, Any]:
    """Child process: open the camera, apply settings, capture, download, delete from the card."""
    import gphoto2 as gp

    try:
        camera = gp.Camera()
        if cfg.model:
            abilities = gp.CameraAbilitiesList()
            abilities.load()
            camera.set_abilities(abilities[abilities.lookup_model(cfg.model)])
        if cfg.port:
            ports = gp.PortInfoList()
            ports.load()
            camera.set_port_info(ports[ports.lookup_path(cfg.port)])
        camera.init()
        try:
            config = camera.get_config()
            _set_choice(gp, config, ("iso",), str(cfg.iso))
            _set_choice(gp, config, ("aperture", "f-number"), f"{cfg.aperture_f:g}")
            if cfg.shutter_s is not None:
                _set_choice(gp, config, ("shutterspeed", "shutterspeed2"), _shutter_label(cfg.shutter_s))
            _set_choice(gp, config, ("imageformat", "imagequality"), cfg.image_format)
            if cfg.image_quality is not None:
                _set_choice(gp, config, ("imagequality", "jpegquality"), cfg.image_quality)
            camera.set_config(config)
            path = camera.capture(gp.GP_CAPTURE_IMAGE)
            camera_file = camera.file_get(path.folder, path.name, gp.GP_FILE_TYPE_NORMAL)
            camera_file.save(out_path)
            info = camera.file_get_info(path.folder, path.name)
            expected = info.file.size
            if expected and os.path.getsize(out_path) != expected:
                raise CameraFault("io", f"downloaded {os.path.getsize(out_path)} bytes, card says {expected}")
            camera.file_delete(path.folder, path.name)
            shutter = None
            with contextlib.suppress(gp.GPhoto2Error):
                shutter = camera.get_config().get_child_by_name("shutterspeed").get_value()
        finally:
            camera.exit()
    except gp.GPhoto2Error as exc:
        raise CameraFault(classify_gphoto2(exc.code), str(exc), exc.code) from None
    size = jpeg_size(Path(out_path))
    return {"width_px": size[0] if size else 1, "height_px": size[1] if size else 1,
            "media_type": "image/jpeg" if size else "image/x-canon-cr2", "extension": "jpg" if size else "cr2",
            "shutter_s": _parse_shutter(shutter, cfg.shutter_s or 0.01)}


class Gphoto2Camera(Camera):
    """A DSLR on USB."""

    def __init__(self, cfg: Gphoto2Config) -> None:
        self.cfg = cfg
        self.camera_id = cfg.camera_id

    def capture(self, out_path: Path) -> CaptureInfo:
        """One shot in a child process with the configured hard timeout."""
        result = run_in_child(_gphoto2_shot, (self.cfg, str(out_path)), self.cfg.capture_timeout_s)
        exposure = Exposure(iso=self.cfg.iso, aperture_f=self.cfg.aperture_f, shutter_s=result["shutter_s"],
                            focal_length_mm=self.cfg.focal_length_mm)
        return CaptureInfo(result["width_px"], result["height_px"], result["media_type"], result["extension"],
                           exposure)

    def usb_reset(self) -> bool:
        """Run usb_reset_command, else USBDEVFS_RESET on the port's device node when the port is usb:BBB,DDD."""
        if self.cfg.usb_reset_command:
            return _run_hook(self.cfg.usb_reset_command, "usb_reset")
        if self.cfg.port and self.cfg.port.startswith("usb:"):
            bus, dev = self.cfg.port[4:].split(",")
            node = f"/dev/bus/usb/{int(bus):03d}/{int(dev):03d}"
            try:
                fd = os.open(node, os.O_WRONLY)
                try:
                    fcntl.ioctl(fd, USBDEVFS_RESET, 0)
                finally:
                    os.close(fd)
                return True
            except OSError as exc:
                log.warning("usb_reset_failed", node=node, error=str(exc))
        return False

    def power_cycle(self) -> bool:
        """Run the configured relay/GPIO hook and wait for the camera to boot."""
        if not self.cfg.power_cycle_command:
            return False
        ok = _run_hook(self.cfg.power_cycle_command, "power_cycle")
        if ok and self.cfg.power_cycle_wait_s:
            import time

            time.sleep(self.cfg.power_cycle_wait_s)
        return ok


def _run_hook(argv: list[str], what: str) -> bool:
    try:
        done = subprocess.run(argv, capture_output=True, timeout=60, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        log.warning(f"{what}_failed", argv=" ".join(argv), error=str(exc))
        return False
    if done.returncode != 0:
        log.warning(f"{what}_failed", argv=" ".join(argv), exit=done.returncode)
    return done.returncode == 0
