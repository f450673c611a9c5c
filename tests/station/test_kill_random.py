"""kill -9 of the daemon at random moments while it captures every second, spools and uploads: nothing lost."""

from __future__ import annotations

import json
import random
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path

from shared.fsutil import sha256_file
from shared.wire import load_sidecar
from station.sim.receipt_writer import process_inbox
from tests.station.helpers import cli, wait_for, write_config


def test_random_kill_9s_lose_duplicate_and_corrupt_nothing(
        tmp_path: Path, start_daemon: Callable[..., subprocess.Popen[bytes]]) -> None:
    inbox, archive, queue = tmp_path / "inbox", tmp_path / "archive", tmp_path / "spool" / "queue"
    config = write_config(tmp_path, camera={"type": "fake", "image_bytes": 600_000, "capture_timeout_s": 20},
                          schedule={"capture_cron": "*/2 * * * * *", "misfire_grace_s": 5},
                          upload={"poll_interval_s": 0.2, "receipt_wait_s": 2, "bandwidth_limit_bytes_s": 300_000,
                                  "transport": {"type": "folder", "path": str(inbox)}})
    seen: set[str] = set()
    stop = threading.Event()

    def watch() -> None:  # every capture that ever had a final name in the spool
        while not stop.is_set():
            seen.update(p.name[: -len(".jpg.json")] for p in queue.glob("*.jpg.json"))
            stop.wait(0.02)

    def start() -> subprocess.Popen[bytes]:  # a stale pid/status file from the killed run must not count
        proc = start_daemon(config)
        wait_for(lambda: json.loads((tmp_path / "state" / "status.json").read_text()).get("pid") == proc.pid)
        return proc

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    rng = random.Random(7)
    try:
        for _ in range(6):
            proc = start()
            deadline = time.monotonic() + rng.uniform(2.0, 5.0)  # long enough for shots on a loaded machine
            while time.monotonic() < deadline:
                process_inbox(inbox, archive)
                time.sleep(0.1)
            proc.send_signal(signal.SIGKILL)
            proc.wait()
        cli(config, "config", "set", "schedule.capture_cron", "0 0 1 1 *")  # stop shooting, drain the queue
        proc = start()

        def drained() -> bool:
            process_inbox(inbox, archive)
            return not any(queue.glob("*.json"))

        wait_for(drained, timeout_s=60)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
    finally:
        stop.set()
        watcher.join(5)
    archived = {load_sidecar(p.read_bytes()).capture_id: p for p in archive.glob("*.jpg.json")}
    assert len(seen) >= 2 and seen <= set(archived)  # captures were taken and every one reached the server
    for capture_id, side in archived.items():
        assert sha256_file(archive / f"{capture_id}.jpg") == load_sidecar(side.read_bytes()).image.sha256
    assert not list(archive.glob("bad-*")) and not list(inbox.glob("*.part"))  # nothing corrupt or half-sent
    assert not any((tmp_path / "spool" / "orphans").iterdir())
