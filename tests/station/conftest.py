"""Fixtures for the station tests: a real sshd, configs, and the CI rule that sshd tests never skip there."""

from __future__ import annotations

import subprocess
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from tests.station.helpers import daemon_starter
from tests.station.sshd_peer import SshdPeer, start_sshd, why_unavailable
from tests.support.peers import require_peer


@pytest.fixture(scope="session")
def sshd() -> Iterator[SshdPeer]:
    """A real OpenSSH sshd on 127.0.0.1 with a chrooted internal-sftp inbox; FAILS under CI=true if missing."""
    reason = why_unavailable()
    require_peer(reason is None, f"OpenSSH sshd ({reason})")
    # The chroot must be root-owned and not group/other writable: keep it out of pytest's 0700 tmp tree.
    workdir = Path(tempfile.mkdtemp(prefix="sw-sshd-"))
    workdir.chmod(0o755)  # sshd reads authorized_keys as the station user
    try:
        peer = start_sshd(workdir / "peer")
    except (RuntimeError, OSError, subprocess.CalledProcessError) as exc:
        require_peer(False, f"OpenSSH sshd (could not start: {exc})")
        raise
    yield peer
    peer.stop()


@pytest.fixture
def start_daemon() -> Iterator[Callable[..., subprocess.Popen[bytes]]]:
    """Start `slopewatch station run` subprocesses (waits for pid and status); all are killed at teardown."""
    yield from daemon_starter()


@pytest.fixture
def small_volume(tmp_path: Path) -> Iterator[Callable[[int], Path]]:
    """Mount real tmpfs volumes of a given size (bytes) under tmp_path: a disk that really fills up."""
    mounted: list[Path] = []

    def mount(size_bytes: int) -> Path:
        target = tmp_path / f"volume{len(mounted)}"
        target.mkdir()
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_bytes}", "tmpfs", str(target)],
                              capture_output=True, text=True)
        if done.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here (needs root): {done.stderr.strip()}")
        mounted.append(target)
        return target

    yield mount
    for target in reversed(mounted):
        subprocess.run(["umount", "-l", str(target)], capture_output=True)
