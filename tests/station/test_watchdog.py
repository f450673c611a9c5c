"""The main loop (the only watchdog pinger) keeps turning while a shot hangs and a setting changes meanwhile."""

from __future__ import annotations

import itertools
import json
import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.station.helpers import cli, wait_for, write_config

WATCHDOG_S = 60.0  # deploy/station/slopewatch-station.service WatchdogSec


def test_setting_change_during_a_hung_shot_never_stalls_the_loop(
        tmp_path: Path, start_daemon: Callable[..., subprocess.Popen[bytes]], request: pytest.FixtureRequest) -> None:
    config = write_config(tmp_path, camera={"type": "fake", "faults": ["hang"], "hang_s": 3600,
                                            "capture_timeout_s": 40, "retries": 0})
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    request.addfinalizer(notify.close)
    notify.bind(str(tmp_path / "notify.sock"))
    start_daemon(config, env={"NOTIFY_SOCKET": str(tmp_path / "notify.sock"), "WATCHDOG_USEC": "2000000"})
    cli(config, "capture-now")
    queue_dir = tmp_path / "spool" / "queue"
    wait_for(lambda: any(p.name.endswith(".hang-pid") for p in queue_dir.iterdir()))
    # a camera setting change needs the camera: before the fix the main loop waited for the hung shot
    assert json.loads(cli(config, "config", "set", "camera.retry_delay_s", "1.5").stdout)["daemon_reloaded"]
    notify.settimeout(WATCHDOG_S / 4)
    pings: list[float] = []
    end = time.monotonic() + 8.0
    while time.monotonic() < end:
        if "WATCHDOG=1" in notify.recv(4096).decode():
            pings.append(time.monotonic())
    gaps = [b - a for a, b in itertools.pairwise(pings)]
    assert len(pings) >= 4 and max(gaps) < WATCHDOG_S / 6, gaps  # 1 s turns; a margin for a loaded machine
    status = json.loads((tmp_path / "state" / "status.json").read_text())
    wait_for(lambda: json.loads((tmp_path / "state" / "status.json").read_text())["updated_at_utc"]
             != status["updated_at_utc"], timeout_s=30)
    assert json.loads((tmp_path / "state" / "status.json").read_text())["main_loop_longest_pause_s"] < WATCHDOG_S / 6
