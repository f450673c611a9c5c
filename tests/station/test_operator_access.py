"""Operator commands as a non-root user, config set of restart-only keys, and status.json written by many threads."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from shared.config.station import SpoolSection
from station.control import Paths, read_status, write_status
from station.spool import Spool
from tests.station.helpers import cli, write_config

NOBODY = 65534


@pytest.fixture
def shared_base() -> Iterator[Path]:
    """A folder other users can read (pytest's tmp tree is 0700)."""
    base = Path(tempfile.mkdtemp(prefix="sw-access-"))
    base.chmod(0o755)
    yield base
    shutil.rmtree(base, ignore_errors=True)


@contextlib.contextmanager
def nobody() -> Iterator[None]:
    """Run the block as user and group nobody (real and effective ids; root kept as the saved id to come back)."""
    if os.geteuid() != 0:
        pytest.skip("needs root to act as another user")
    groups = os.getgroups()
    os.setgroups([])
    os.setresgid(NOBODY, NOBODY, 0)
    os.setresuid(NOBODY, NOBODY, 0)
    try:
        yield
    finally:
        os.setresuid(0, 0, 0)
        os.setresgid(0, 0, 0)
        os.setgroups(groups)


def as_nobody(config: Path, *args: str) -> subprocess.CompletedProcess[str]:
    with nobody():
        return cli(config, *args, check=False)


def test_non_root_operator_is_told_what_is_needed(shared_base: Path, request: pytest.FixtureRequest) -> None:
    config = write_config(shared_base)
    config.chmod(0o644)
    paths = Paths(shared_base / "state")
    paths.ensure()
    for folder in (paths.root, paths.requests):
        folder.chmod(0o755)
    decoy = subprocess.Popen(["sleep", "600"])  # a live root-owned "daemon", like the real one
    request.addfinalizer(lambda: (decoy.kill(), decoy.wait()))
    paths.pid.write_text(f"{decoy.pid}\n")
    write_status(paths, {"station_id": "left", "running": True})
    paths.status.chmod(0o644)
    Spool(shared_base / "spool", SpoolSection())
    (shared_base / "spool").chmod(0o755)
    for sub in (shared_base / "spool").iterdir():
        sub.chmod(0o755)
    before = config.read_bytes()
    import station.daemon  # noqa: F401 - the interpreter's own files are not readable by nobody here
    cli(config, "status", "--json")  # every command module imported while still root

    shot = as_nobody(config, "capture-now")
    assert shot.returncode == 1 and "Traceback" not in shot.stderr, shot.stderr
    assert str(paths.requests) in shot.stderr and "sudo slopewatch station capture-now" in shot.stderr

    refused = as_nobody(config, "config", "set", "schedule.capture_cron", "30 6 * * *")
    assert refused.returncode == 1 and "Traceback" not in refused.stderr, refused.stderr
    assert "no permission to write" in refused.stderr and "sudo" in refused.stderr
    shared_base.chmod(0o777)  # a folder the operator may write: the new file would change owner
    try:
        kept = as_nobody(config, "config", "set", "schedule.capture_cron", "30 6 * * *")
    finally:
        shared_base.chmod(0o755)
    assert kept.returncode == 1 and "would change its owner" in kept.stderr, kept.stderr
    assert config.read_bytes() == before and config.stat().st_uid == 0
    assert not [p for p in shared_base.iterdir() if ".tmp-" in p.name]

    status = as_nobody(config, "status", "--json")
    assert status.returncode == 0, status.stderr
    assert json.loads(status.stdout)["daemon_running"] is True
    paths.status.chmod(0o640)
    (paths.root / "daemon.log").write_text("time=2026-05-01T08:00:00Z level=info event=x\n")
    (paths.root / "daemon.log").chmod(0o640)
    for args in (("status",), ("logs",)):
        closed = as_nobody(config, *args)
        assert closed.returncode == 1 and "Traceback" not in closed.stderr, closed.stderr
        assert f"sudo slopewatch station {args[0]}" in closed.stderr and "no permission to read" in closed.stderr


def test_config_set_state_dir_keeps_the_running_daemon(
        tmp_path: Path, start_daemon: Callable[..., subprocess.Popen[bytes]]) -> None:
    config = write_config(tmp_path)
    start_daemon(config)
    before = config.read_text()
    moved = cli(config, "config", "set", "state_dir", str(tmp_path / "elsewhere"), check=False)
    assert moved.returncode == 1 and "state_dir" in moved.stderr and "stop it first" in moved.stderr
    assert config.read_text() == before
    assert json.loads(cli(config, "status", "--json").stdout)["daemon_running"] is True


def test_status_json_survives_writers_on_many_threads(tmp_path: Path) -> None:
    paths = Paths(tmp_path)
    errors: list[BaseException] = []

    def writer(n: int) -> None:
        try:
            for i in range(150):
                write_status(paths, {"writer": n, "i": i, "pad": "x" * 20_000})
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(n,)) for n in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    doc = read_status(paths)
    assert doc is not None and doc["i"] == 149
