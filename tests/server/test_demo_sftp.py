"""The demo's local sshd: a real OpenSSH session with the station's settings, and a clear reason without it."""

from __future__ import annotations

import shutil
from pathlib import Path

import paramiko
import pytest

from server.demo.sftp import start_local_sshd
from tests.support.peers import require_peer


def test_local_sshd_takes_an_upload_with_the_pinned_key(tmp_path: Path) -> None:
    require_peer(bool(shutil.which("sshd") or Path("/usr/sbin/sshd").exists()), "OpenSSH sshd")
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    sshd, how = start_local_sshd(tmp_path / "sshd", inbox)
    assert sshd is not None, how
    try:
        t = sshd.transport(inbox)
        assert t["type"] == "sftp" and t["remote_dir"] == str(inbox) and f"127.0.0.1:{sshd.port}" in how
        client = paramiko.SSHClient()
        client.load_host_keys(t["known_hosts_file"])
        client.set_missing_host_key_policy(paramiko.RejectPolicy())
        client.connect("127.0.0.1", port=t["port"], username=t["username"], key_filename=t["key_file"],
                       allow_agent=False, look_for_keys=False, timeout=10)
        with client.open_sftp() as sftp:
            with sftp.open(f"{inbox}/a.jpg.part", "wb") as handle:
                handle.write(b"picture")
            sftp.posix_rename(f"{inbox}/a.jpg.part", f"{inbox}/a.jpg")
        client.close()
        assert (inbox / "a.jpg").read_bytes() == b"picture"
        # another host key on the same port is refused: the pin is real
        other = paramiko.SSHClient()
        other.set_missing_host_key_policy(paramiko.RejectPolicy())
        with pytest.raises(paramiko.SSHException):
            other.connect("127.0.0.1", port=t["port"], username=t["username"], key_filename=t["key_file"],
                          allow_agent=False, look_for_keys=False, timeout=10)
        other.close()
    finally:
        sshd.stop()
    assert sshd.proc.poll() is not None


def test_without_openssh_the_reason_is_given(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import server.demo.sftp as sftp

    monkeypatch.setattr(sftp.shutil, "which", lambda name: None)
    monkeypatch.setattr(sftp, "SSHD_FALLBACK", tmp_path / "no-sshd-here")
    sshd, how = start_local_sshd(tmp_path / "sshd", tmp_path)
    assert sshd is None and "openssh-server" in how
