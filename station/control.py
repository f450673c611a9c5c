"""How the operator CLI talks to a running daemon: pid file, status file, request files, signals."""

from __future__ import annotations

import contextlib
import grp
import json
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

from shared.errors import SlopewatchError
from shared.fsutil import atomic_write_text

STATUS_FORMAT_VERSION = 1
_STATUS_LOCK = threading.Lock()  # capture, telemetry, upload and main-loop threads all refresh status.json


def access_needed(path: Path, command: str) -> str:
    """What a non-root operator needs to write into path: sudo, or the group that owns it."""
    folder = path if path.is_dir() else path.parent
    try:
        group = grp.getgrgid(folder.stat().st_gid).gr_name
    except (KeyError, OSError):
        group = None
    joined = f" or join the group '{group}' that owns {folder} (sudo usermod -aG {group} $USER, then log in again)" \
        if group and group != "root" else ""
    return f"run it as root (sudo slopewatch station {command}){joined}"


class Paths:
    """Files under state_dir."""

    def __init__(self, state_dir: str | Path) -> None:
        self.root = Path(state_dir)
        self.pid = self.root / "daemon.pid"
        self.status = self.root / "status.json"
        self.log = self.root / "daemon.log"
        self.requests = self.root / "requests"

    def ensure(self) -> None:
        """Create the folders."""
        self.requests.mkdir(parents=True, exist_ok=True)

    def drop_temp_files(self) -> int:
        """Remove temp files a crash left in state_dir and requests/ (daemon start)."""
        dropped = 0
        for folder in (self.root, self.requests):
            for path in folder.glob(".*.tmp-*"):
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()
                    dropped += 1
        return dropped


def daemon_pid(paths: Paths) -> int | None:
    """The running daemon's pid, or None when none is running."""
    try:
        pid = int(paths.pid.read_text().strip())
    except (FileNotFoundError, ValueError):
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        return pid
    return pid


def signal_daemon(paths: Paths, signum: int) -> bool:
    """Send a signal to the running daemon; False when none runs."""
    pid = daemon_pid(paths)
    if pid is None:
        return False
    with contextlib.suppress(ProcessLookupError, PermissionError):  # another user's daemon: use a request
        os.kill(pid, signum)
        return True
    return False


def write_status(paths: Paths, status: dict[str, Any]) -> None:
    """Atomically replace status.json."""
    doc = {"format_version": STATUS_FORMAT_VERSION, **status}
    text = json.dumps(doc, indent=2, sort_keys=True, default=str) + "\n"
    with _STATUS_LOCK:  # one temp name per process: two threads at once would tear it
        atomic_write_text(paths.status, text)


def read_status(paths: Paths) -> dict[str, Any] | None:
    """The daemon's last status, or None; SlopewatchError saying what is needed when it may not be read."""
    try:
        doc = json.loads(paths.status.read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    except PermissionError:
        raise SlopewatchError(f"no permission to read {paths.status}; {access_needed(paths.root, 'status')}") \
            from None
    if not isinstance(doc, dict) or doc.get("format_version", 0) > STATUS_FORMAT_VERSION:
        return None
    return doc


def submit_request(paths: Paths, kind: str, command: str | None = None, **fields: Any) -> str:
    """Drop a request file for the daemon and wake it (SIGUSR1); return the request id.

    The daemon also reads requests on its own every second, so a waking signal it may not receive (another
    user's process) only costs that second. A folder the caller may not write raises SlopewatchError saying
    what is needed.
    """
    request_id = f"{time.time_ns()}-{kind}"
    try:
        paths.ensure()
        atomic_write_text(paths.requests / f"{request_id}.json",
                          json.dumps({"format_version": 1, "kind": kind, **fields}) + "\n")
    except PermissionError:
        raise SlopewatchError(f"no permission to write a request into {paths.requests}; "
                              f"{access_needed(paths.requests, command or kind)}") from None
    signal_daemon(paths, signal.SIGUSR1)
    return request_id


def pending_requests(paths: Paths) -> list[tuple[str, dict[str, Any]]]:
    """Requests not yet answered (oldest first); each stays on disk until write_result, so it survives a crash."""
    out: list[tuple[str, dict[str, Any]]] = []
    if not paths.requests.is_dir():
        return out
    for path in sorted(paths.requests.glob("*.json")):
        if path.name.startswith(".") or path.name.endswith(".result.json"):
            continue
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            doc = {"kind": "invalid"}
        out.append((path.name[:-5], doc))
    return out


def write_result(paths: Paths, request_id: str, result: dict[str, Any]) -> None:
    """Answer a request and retire it."""
    atomic_write_text(paths.requests / f"{request_id}.result.json", json.dumps(result) + "\n")
    with contextlib.suppress(FileNotFoundError):
        (paths.requests / f"{request_id}.json").unlink()


def wait_result(paths: Paths, request_id: str, timeout_s: float) -> dict[str, Any] | None:
    """Wait for a request's answer (removed once read)."""
    path = paths.requests / f"{request_id}.result.json"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists():
            doc: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
            with contextlib.suppress(PermissionError):  # the daemon drops stale answers itself
                path.unlink()
            return doc
        time.sleep(0.1)
    return None
