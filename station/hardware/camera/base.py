"""The Camera interface, its fault kinds, and the child-process runner that gives every shot a hard timeout."""

from __future__ import annotations

import contextlib
import ctypes
import errno
import multiprocessing
import os
import signal
import struct
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from shared.wire import Exposure

FaultKind = Literal["busy", "io", "usb", "timeout", "not_found", "unsupported", "camera_error", "file_not_found",
                    "disk_full", "unknown"]
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})

# libgphoto2 result codes (PLATFORM-NOTES) -> fault kind.
GPHOTO2_CODES: dict[int, FaultKind] = {
    -52: "usb", -53: "usb", -110: "busy", -7: "io", -6: "unsupported", -10: "timeout",
    -113: "camera_error", -108: "file_not_found", -105: "not_found",
}


def classify_gphoto2(code: int) -> FaultKind:
    """Map a libgphoto2 error code to one of a few fault kinds."""
    return GPHOTO2_CODES.get(code, "unknown")


class CameraFault(Exception):
    """One failed shot: its kind decides the escalation (station/hardware/camera/supervisor.py)."""

    def __init__(self, kind: FaultKind, message: str, code: int | None = None) -> None:
        super().__init__(f"{kind}: {message}")
        self.kind: FaultKind = kind
        self.code = code
        self.message = message


@dataclass(frozen=True)
class CaptureInfo:
    """What a shot produced besides the picture bytes (already written to the given path)."""

    width_px: int
    height_px: int
    media_type: str
    extension: str
    exposure: Exposure


class Camera(ABC):
    """One camera: capture a picture into a path."""

    camera_id: str

    @abstractmethod
    def capture(self, out_path: Path) -> CaptureInfo:
        """Take one picture, write it to out_path, raise CameraFault on failure."""

    def usb_reset(self) -> bool:
        """Reset the camera's USB port; False when not possible."""
        return False

    def power_cycle(self) -> bool:
        """Cut and restore the camera's power; False when not possible."""
        return False

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release helper processes or ports."""


def die_with_parent() -> None:
    """Linux: SIGKILL this process when its parent dies, so a hung shot never outlives a killed daemon."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        pass


def _release_forkserver() -> None:
    """Close the forkserver's keep-alive fd that every forked child inherits.

    Without this a hung shot keeps the forkserver alive after the daemon died, and the forkserver keeps
    the shot alive: with it, the forkserver exits with the daemon and the shot dies with the forkserver.
    """
    from multiprocessing import forkserver

    server = getattr(forkserver, "_forkserver", None)
    fd = getattr(server, "_forkserver_alive_fd", None)
    if isinstance(fd, int):
        with contextlib.suppress(OSError):
            os.close(fd)
        server._forkserver_alive_fd = None  # type: ignore[union-attr]


def _child_main(conn: Any, target: Callable[..., dict[str, Any]], args: tuple[Any, ...]) -> None:
    die_with_parent()
    _release_forkserver()
    try:
        conn.send(("ok", target(*args)))
    except CameraFault as exc:
        conn.send(("fault", exc.kind, exc.message, exc.code))
    except OSError as exc:  # the picture could not be written: the spool volume, not the camera
        kind = "disk_full" if exc.errno in DISK_FULL_ERRNOS else "unknown"
        conn.send(("fault", kind, f"{type(exc).__name__}: {exc}", None))
    except BaseException as exc:
        conn.send(("fault", "unknown", f"{type(exc).__name__}: {exc}", None))
    finally:
        conn.close()


PR_SET_PDEATHSIG = 1
_CONTEXT: Any = None


def _context() -> Any:
    """A forkserver context: each shot forks a clean single-threaded server (no daemon threads inherited)."""
    global _CONTEXT
    if _CONTEXT is None:
        _CONTEXT = multiprocessing.get_context("forkserver")
        _CONTEXT.set_forkserver_preload(["station.hardware.camera.base", "station.hardware.camera.fake",
                                         "station.hardware.camera.gphoto2"])
    return _CONTEXT


def _stop_helpers() -> None:
    """Stop the forkserver and resource tracker between shots (~47 MB RSS idle; the next shot restarts them)."""
    from multiprocessing import forkserver, resource_tracker

    for helper in (getattr(forkserver, "_forkserver", None), getattr(resource_tracker, "_resource_tracker", None)):
        stop = getattr(helper, "_stop", None)
        if stop is not None:
            with contextlib.suppress(Exception):
                stop()


def run_in_child(target: Callable[..., dict[str, Any]], args: tuple[Any, ...], timeout_s: float) -> dict[str, Any]:
    """Run target(*args) in a fresh process; kill it after timeout_s and raise CameraFault('timeout')."""
    ctx = _context()
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child_main, args=(child, target, args), daemon=True)
    proc.start()
    child.close()
    try:
        if not parent.poll(timeout_s):
            proc.kill()
            raise CameraFault("timeout", f"no answer within {timeout_s:g} s; child killed")
        try:
            message = parent.recv()
        except EOFError:
            raise CameraFault("unknown", f"capture process died (exit {proc.exitcode})") from None
    finally:
        proc.join(5.0)
        if proc.is_alive():
            proc.kill()
            proc.join()
        parent.close()
        _stop_helpers()
    if message[0] == "ok":
        result: dict[str, Any] = message[1]
        return result
    raise CameraFault(message[1], message[2], message[3])


def jpeg_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a JPEG's SOF marker, or None when not a JPEG."""
    with open(path, "rb") as handle:
        if handle.read(2) != b"\xff\xd8":
            return None
        while True:
            marker = handle.read(2)
            if len(marker) < 2 or marker[0] != 0xFF:
                return None
            if marker[1] in (0xD8, 0x01) or 0xD0 <= marker[1] <= 0xD7:
                continue
            length_bytes = handle.read(2)
            if len(length_bytes) < 2:
                return None
            (length,) = struct.unpack(">H", length_bytes)
            if marker[1] in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                data = handle.read(5)
                if len(data) < 5:
                    return None
                height, width = struct.unpack(">HH", data[1:5])
                return width, height
            handle.seek(length - 2, 1)
