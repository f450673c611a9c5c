"""Read-only commands with a broken station.toml, the human status, logs --since/--follow, `| head`."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

from shared.config.station import SpoolSection
from station.commands.logs import parse_since
from station.spool import Spool
from tests.station.helpers import ROOT, cli, store_fake_capture, write_config


def test_broken_config_still_shows_status_queue_and_logs(
        tmp_path: Path, start_daemon: Callable[..., subprocess.Popen[bytes]]) -> None:
    config = write_config(tmp_path)
    start_daemon(config)
    assert json.loads(cli(config, "capture-now", "--wait-s", "30").stdout)["result"] == "stored"
    good = config.read_text()
    assert json.loads(cli(config, "status", "--json").stdout)["config_file"]["same_as_daemon"] is True
    config.write_text(good.replace("0 0 1 1 *", "0 0 2 1 *"))  # edited by hand, no reload
    edited = cli(config, "status")
    assert "changed since the daemon loaded it" in edited.stdout and "systemctl reload" in edited.stdout
    config.write_text(good.replace('station_id = "left"', 'station_id = "Left Box!"'))
    for args in (("status",), ("status", "--json"), ("queue", "list"), ("logs", "-n", "3")):
        done = cli(config, *args)
        said = done.stderr if args != ("status",) else done.stdout  # the summary carries it in its text
        assert "station_id" in said and "invalid" in said and "the daemon (pid" in said, args
    status = json.loads(cli(config, "status", "--json").stdout)
    assert status["config_file"]["valid"] is False and "station_id" in status["config_file"]["error"]
    assert status["daemon_running"] and status["config"]["running"]["station_id"] == "left"
    assert json.loads(cli(config, "queue", "list").stdout)["count"] == 1
    text = cli(config, "status").stdout
    assert text.startswith("station left: running (pid") and "CONFIG:" in text
    # garbage that is not even TOML: the default state folder is not this test's, so name the file's error
    config.write_text("station_id = = =")
    broken = cli(config, "status", check=False)
    assert broken.returncode == 1 and str(config) in broken.stderr


def test_status_after_a_crash_says_not_running_and_reads_as_a_summary(
        tmp_path: Path, start_daemon: Callable[..., subprocess.Popen[bytes]]) -> None:
    config = write_config(tmp_path)
    proc = start_daemon(config)
    store_fake_capture(Spool(tmp_path / "spool", SpoolSection()), size=2_500_000)
    proc.kill()
    proc.wait()
    status = json.loads(cli(config, "status", "--json").stdout)
    assert status["running"] is False and status["daemon_running"] is False
    assert status["last_status_said_running"] is True
    text = cli(config, "status").stdout
    assert "NOT RUNNING" in text and "crashed or was killed" in text
    assert "2.5 MB" in text and " UTC" in text and "clock: never checked" in text
    assert status["clock"]["offset_s"] is None


def test_logs_since_and_follow(tmp_path: Path) -> None:
    config = write_config(tmp_path)
    state = tmp_path / "state"
    state.mkdir()
    log = state / "daemon.log"
    log.write_text("time=2026-05-01T07:00:00Z level=info component=x event=old\n"
                   "time=2026-05-01T09:00:00Z level=info component=x event=new\n")
    (state / "status.json").write_text("{}")
    out = cli(config, "logs", "--since", "2026-05-01 08:00").stdout
    assert "event=new" in out and "event=old" not in out
    assert parse_since("2h", datetime(2026, 5, 1, 10, tzinfo=UTC)) == datetime(2026, 5, 1, 8, tzinfo=UTC)
    bad = cli(config, "logs", "--since", "yesterday-ish", check=False)
    assert bad.returncode == 1 and "--since" in bad.stderr
    with subprocess.Popen([sys.executable, "-m", "shared.cli", "station", "logs", "--config", str(config), "-n", "1",
                           "--follow", "--grep", "event=later"], cwd=ROOT, stdout=subprocess.PIPE,
                          stderr=subprocess.DEVNULL, text=True) as follower:
        try:
            time.sleep(1.0)  # let it reach the end of the file
            with open(log, "a") as handle:
                handle.write("time=2026-05-01T09:05:00Z level=info component=x event=later\n")
            assert follower.stdout is not None
            assert "event=later" in follower.stdout.readline()
        finally:
            follower.kill()


def test_queue_list_into_head_ends_without_a_traceback(tmp_path: Path) -> None:
    config = write_config(tmp_path)
    spool = Spool(tmp_path / "spool", SpoolSection())
    for i in range(300):
        store_fake_capture(spool, size=100, index=i)
    done = subprocess.run(f"{sys.executable} -m shared.cli station queue list --config {config} | head -n 2",
                          shell=True, cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0 and len(done.stdout.splitlines()) == 2
    assert "Traceback" not in done.stderr and "BrokenPipe" not in done.stderr, done.stderr


def test_summary_shows_the_upload_on_a_slow_link_in_mb_and_utc() -> None:
    from station.summary import summary

    text = summary({
        "station_id": "left", "daemon_running": True, "pid": 42, "updated_at_utc": "2026-05-01T08:00:05Z",
        "last_capture": {"result": "stored", "at_utc": "2026-05-01T08:00:00.123Z", "capture_id": "c1"},
        "next_capture_utc": "2026-05-01T10:00:00Z",
        "queue": {"count": 3, "bytes": 36_000_000, "free_bytes": 4_500_000_000, "quota_bytes": 8_000_000_000},
        "upload": {"current": {"file": "c0.jpg", "done_bytes": 3_000_000, "total_bytes": 12_000_000,
                               "rate_bytes_s": 3000.0}, "consecutive_failures": 2,
                   "next_retry_utc": "2026-05-01T08:05:00Z", "last_error": "sftp: timeout"},
        "clock": {"offset_s": -0.02, "synced": True},
    })
    assert "station left: running (pid 42); status of 2026-05-01 08:00:05 UTC" in text
    assert "last shot: stored at 2026-05-01 08:00:00 UTC c1" in text
    assert "queue: 3 picture(s), 36.0 MB of 8000.0 MB quota; 4500.0 MB free" in text
    assert "sending c0.jpg: 3.0 MB of 12.0 MB (25 %) at 3.0 kB/s, 50 min 00 s left" in text
    assert "next retry 2026-05-01 08:05:00 UTC" in text and "last error: sftp: timeout" in text
    assert "clock: offset -0.020 s, synced" in text


def test_upload_progress_reaches_the_uploader_status(tmp_path: Path) -> None:
    from shared.config.station import UploadSection
    from station.transport import RemoteWriter
    from station.transport_folder import FolderTransport
    from station.uploader import Uploader

    spool = Spool(tmp_path / "spool", SpoolSection())
    stored = store_fake_capture(spool, size=300_000)
    (tmp_path / "inbox").mkdir()
    seen: list[dict[str, object]] = []

    class Watched(FolderTransport):
        def open_write(self, path: str, offset: int) -> RemoteWriter:
            writer = super().open_write(path, offset)
            real = writer.write

            def write(data: bytes) -> None:
                if up.current is not None:
                    seen.append(dict(up.current))
                real(data)

            writer.write = write  # type: ignore[method-assign]
            return writer

    up = Uploader(spool, lambda: Watched(tmp_path / "inbox"), UploadSection(chunk_bytes=65536))
    assert up.run_round().uploaded == [stored.capture_id]
    pictures = [s for s in seen if s["file"] == stored.file_name]
    assert len(pictures) >= 4 and pictures[-1]["total_bytes"] == 300_000
    assert [s["done_bytes"] for s in pictures] == sorted(s["done_bytes"] for s in pictures)  # type: ignore[type-var]
    assert up.current is None and up.status()["current"] is None
