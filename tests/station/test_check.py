"""`station check` (one line per item, OK / FAIL with the fix) and `config validate` checking named files."""

from __future__ import annotations

import json
import subprocess
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from station.sim.receipt_writer import process_inbox
from tests.station.helpers import cli, write_config
from tests.station.sshd_peer import USER, SshdPeer


def lines_by_item(text: str) -> dict[str, str]:
    return {line.split()[1]: line for line in text.splitlines() if line.split()}


@pytest.fixture
def server_ingest() -> Iterator[Callable[[Path, Path], None]]:
    """Receipt whatever arrives in an inbox, every 0.2 s, until the test ends (the server's ingest)."""
    stop = threading.Event()
    threads: list[threading.Thread] = []

    def start(inbox: Path, archive: Path) -> None:
        def loop() -> None:
            while not stop.wait(0.2):
                process_inbox(inbox, archive)

        thread = threading.Thread(target=loop, daemon=True)
        thread.start()
        threads.append(thread)

    yield start
    stop.set()
    for thread in threads:
        thread.join(5)


def test_check_passes_on_a_healthy_box_and_receipts_the_test_shot(
        tmp_path: Path, server_ingest: Callable[[Path, Path], None]) -> None:
    config = write_config(tmp_path, modem__type="fake")
    server_ingest(tmp_path / "inbox", tmp_path / "archive")
    done = cli(config, "check", "--receipt-wait-s", "30")
    items = lines_by_item(done.stdout)
    assert list(items) == ["config", "files", "spool", "clock", "sensors", "modem", "camera", "host", "upload"]
    for item in ("config", "files", "spool", "sensors", "modem", "camera", "upload"):
        assert items[item].startswith("OK "), items[item]
    assert items["clock"].startswith("SKIP") and items["host"].startswith("SKIP")
    assert "receipted" in items["upload"]
    assert len(list((tmp_path / "archive").glob("*.jpg"))) == 1  # the real shot went all the way


def test_check_names_each_failure_with_its_fix(tmp_path: Path) -> None:
    config = write_config(tmp_path, camera={"type": "fake", "faults": ["not_found"]},
                          sensors={"type": "serial", "port": str(tmp_path / "ttyNOPE")},
                          upload={"transport": {"type": "sftp", "host": "127.0.0.1", "port": 1, "username": "x",
                                                "key_file": str(tmp_path / "id_ed25519"),
                                                "known_hosts_file": str(tmp_path / "known_hosts")}})
    done = cli(config, "check", "--receipt-wait-s", "5", check=False)
    assert done.returncode == 1
    items = lines_by_item(done.stdout)
    assert items["files"].startswith("FAIL") and "upload.transport.key_file" in items["files"]
    assert "sensors.port" in items["files"] and "-> fix:" in items["files"]
    assert items["camera"].startswith("FAIL") and "gphoto2 --auto-detect" in items["camera"]
    assert items["sensors"].startswith("FAIL") and "-> fix:" in items["sensors"]
    assert items["host"].startswith("FAIL") and "ssh-keyscan" in items["host"]
    assert items["upload"].startswith("SKIP")
    doc = json.loads(cli(config, "check", "--json", "--receipt-wait-s", "5", check=False).stdout)
    assert doc["ok"] is False and {c["item"] for c in doc["checks"] if c["state"] == "FAIL"} >= {"files", "camera"}


def test_config_validate_checks_the_files_it_names(tmp_path: Path) -> None:
    config = write_config(tmp_path, modem={"type": "serial", "port": str(tmp_path / "ttyMODEM")})
    bad = cli(config, "config", "validate", check=False)
    assert bad.returncode == 1 and "modem.port" in bad.stderr and str(tmp_path / "ttyMODEM") in bad.stderr
    assert json.loads(cli(config, "config", "validate", "--syntax-only").stdout)["valid"] is True
    (tmp_path / "ttyMODEM").touch()
    assert json.loads(cli(config, "config", "validate").stdout)["files_checked"] is True


@pytest.mark.sshd
def test_check_over_sftp_pins_the_host_key_and_gets_the_receipt(
        sshd: SshdPeer, tmp_path: Path, server_ingest: Callable[[Path, Path], None]) -> None:
    for path in sshd.inbox.iterdir():
        if path.is_file():
            path.unlink()
    transport = {"type": "sftp", "host": "127.0.0.1", "port": sshd.port, "username": USER,
                 "key_file": str(sshd.client_key), "known_hosts_file": str(sshd.known_hosts()),
                 "remote_dir": "inbox", "timeout_s": 5.0}
    config = write_config(tmp_path, upload={"transport": transport, "poll_interval_s": 0.2})
    server_ingest(sshd.inbox, tmp_path / "archive")
    items = lines_by_item(cli(config, "check", "--receipt-wait-s", "30").stdout)
    assert items["host"].startswith("OK") and items["upload"].startswith("OK"), items
    wrong = tmp_path / "known_hosts_wrong"
    wrong.write_text(f"[127.0.0.1]:{sshd.port} ssh-ed25519 "
                     "AAAAC3NzaC1lZDI1NTE5AAAAIOMqqnkVzrm0SdG6UOoqKLsabgH5C9okWi0dh2l9GKJl\n")
    config = write_config(tmp_path, upload={"transport": {**transport, "known_hosts_file": str(wrong)}})
    items = lines_by_item(cli(config, "check", "--receipt-wait-s", "3", check=False).stdout)
    assert items["host"].startswith("FAIL") and "not the pinned one" in items["host"]


def test_check_on_a_live_box_shoots_and_uploads_through_the_daemon(
        tmp_path: Path, start_daemon: Callable[..., subprocess.Popen[bytes]],
        server_ingest: Callable[[Path, Path], None]) -> None:
    config = write_config(tmp_path, modem__type="fake")
    start_daemon(config)
    server_ingest(tmp_path / "inbox", tmp_path / "archive")
    items = lines_by_item(cli(config, "check", "--receipt-wait-s", "60").stdout)
    assert items["camera"].startswith("OK") and "stored as" in items["camera"], items
    assert items["upload"].startswith("OK") and items["sensors"].startswith("OK"), items
    log = (tmp_path / "state" / "daemon.log").read_text()
    assert "event=stored" in log and "event=confirmed" in log  # the daemon did the shot and the upload
