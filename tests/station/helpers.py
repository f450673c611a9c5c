"""Small builders for station tests."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import tomli_w

from shared import cli as shared_cli
from shared.wire import CaptureSidecar, ClockState, Exposure, ImageFile, SensorReadings, make_capture_id
from station.spool import QueuedCapture, Spool

BASE = datetime(2026, 5, 1, 8, 0, tzinfo=UTC)


def store_fake_capture(spool: Spool, size: int = 5000, index: int = 0, when: datetime | None = None,
                       station_id: str = "left") -> QueuedCapture:
    """Put one random picture with a valid sidecar into the spool through the real commit path."""
    import hashlib

    when = when or BASE + timedelta(minutes=index)
    capture_id = make_capture_id(station_id, "cam", when, index % 10000)
    data = os.urandom(size)
    temp = spool.temp_path(f"{capture_id}.img")
    temp.write_bytes(data)
    sidecar = CaptureSidecar(
        station_id=station_id, camera_id="cam", capture_id=capture_id, captured_at_utc=when, monotonic_s=1.0,
        clock=ClockState(offset_s=0.0, synced=True), exposure=Exposure(iso=100, aperture_f=8.0, shutter_s=0.01,
                                                                       focal_length_mm=50.0),
        image=ImageFile(file_name=f"{capture_id}.jpg", byte_size=size, sha256=hashlib.sha256(data).hexdigest(),
                        width_px=10, height_px=10),
        sensors=SensorReadings(), software_version="test",
    )
    return spool.commit(temp, sidecar)


ROOT = Path(__file__).resolve().parents[2]


def write_config(base: Path, **overrides: object) -> Path:
    cfg: dict[str, object] = {
        "station_id": "left", "spool_dir": str(base / "spool"), "state_dir": str(base / "state"),
        "camera": {"type": "fake", "image_bytes": 50_000, "capture_timeout_s": 20},
        "schedule": {"capture_cron": "0 0 1 1 *"},
        "clock": {"enabled": False},
        "sensors": {"type": "fake"},
        "upload": {"poll_interval_s": 0.2, "receipt_wait_s": 3600,
                   "transport": {"type": "folder", "path": str(base / "inbox")}},
    }
    for key, value in overrides.items():
        section, _, name = key.partition("__")
        if name:
            cfg.setdefault(section, {})[name] = value  # type: ignore[index]
        else:
            cfg[section] = value
    (base / "inbox").mkdir(exist_ok=True)
    path = base / "station.toml"
    path.write_text(tomli_w.dumps(cfg))
    return path


def cli(config: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    """Run one `slopewatch station` command in this process (the daemon is the only subprocess)."""
    out, err = io.StringIO(), io.StringIO()
    argv = ["station", *args[:1], "--config", str(config), *args[1:]]
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = shared_cli.main(argv)
        except SystemExit as exc:  # argparse errors
            code = int(exc.code or 0)
    done = subprocess.CompletedProcess(argv, code, out.getvalue(), err.getvalue())
    if check:
        assert done.returncode == 0, done.stderr
    return done


def wait_for(predicate: Callable[[], bool], timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError("condition not reached in time")


def daemon_starter() -> Iterator[Callable[..., subprocess.Popen[bytes]]]:
    procs: list[subprocess.Popen[bytes]] = []

    def start(config: Path, env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
        proc = subprocess.Popen([sys.executable, "-m", "shared.cli", "station", "run", "--config", str(config)],
                                cwd=ROOT, stderr=subprocess.DEVNULL, env={**os.environ, **(env or {})})
        procs.append(proc)
        state = Path(json.loads(cli(config, "config", "show").stdout)["state_dir"])
        wait_for(lambda: (state / "daemon.pid").exists() and (state / "status.json").exists())
        return proc

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait()




def fill_volume(folder: Path, leave_bytes: int = 0) -> Path:
    """Fill the file system holding folder until writes fail with ENOSPC (or only leave_bytes stay free)."""
    import errno
    import shutil

    filler = folder / f"filler-{time.monotonic_ns()}.bin"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    try:
        while (want := shutil.disk_usage(folder).free - leave_bytes) > 0:
            os.write(fd, b"\0" * min(65536, want))
    except OSError as exc:
        if exc.errno != errno.ENOSPC:
            raise
    finally:
        os.close(fd)
    return filler
