"""The demo's upload path: a throwaway OpenSSH sshd on loopback (key auth, pinned host key), or why not.

No chroot (that needs root and a system user): sshd runs as whoever runs the demo, accepts only that user
with a fresh key, and the stations upload to absolute inbox paths. When sshd is missing or does not come
up, the demo falls back to the folder transport and says why.
"""

from __future__ import annotations

import getpass
import os
import shutil
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from server.demo.mailsink import free_port


@dataclass
class LocalSshd:
    """A running sshd and what a station needs to reach it."""

    port: int
    user: str
    client_key: Path
    known_hosts: Path
    proc: subprocess.Popen[bytes]

    def transport(self, inbox: Path) -> dict[str, Any]:
        """The [upload.transport] table of a station uploading into inbox."""
        return {"type": "sftp", "host": "127.0.0.1", "port": self.port, "username": self.user,
                "key_file": str(self.client_key), "known_hosts_file": str(self.known_hosts),
                "remote_dir": str(inbox), "timeout_s": 10.0}

    def stop(self) -> None:
        """Stop sshd."""
        stop_process(self.proc)


def stop_process(proc: subprocess.Popen[bytes], timeout_s: float = 5.0) -> None:
    """SIGTERM, then SIGKILL if the process is still there after timeout_s; reaped either way."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


SSHD_FALLBACK = Path("/usr/sbin/sshd")  # Debian's sshd is not on a normal user's PATH


def _check(sshd: LocalSshd, inbox: Path) -> None:
    """One SFTP session with the station's settings: pinned host key, key auth, the inbox listed."""
    import paramiko

    client = paramiko.SSHClient()
    client.load_host_keys(str(sshd.known_hosts))
    client.set_missing_host_key_policy(paramiko.RejectPolicy())
    try:
        client.connect("127.0.0.1", port=sshd.port, username=sshd.user, key_filename=str(sshd.client_key),
                       allow_agent=False, look_for_keys=False, timeout=10.0)
        sftp = client.open_sftp()
        sftp.listdir(str(inbox))
        sftp.close()
    finally:
        client.close()


def start_local_sshd(folder: Path, inbox: Path) -> tuple[LocalSshd | None, str]:
    """Start sshd on 127.0.0.1 and check one SFTP session into inbox; (None, reason) when that fails."""
    sshd_bin = shutil.which("sshd") or (str(SSHD_FALLBACK) if SSHD_FALLBACK.exists() else None)
    keygen = shutil.which("ssh-keygen")
    if sshd_bin is None or keygen is None:
        return None, "OpenSSH server not installed (apt-get install openssh-server)"
    if os.geteuid() == 0:
        Path("/run/sshd").mkdir(mode=0o755, exist_ok=True)  # sshd's privilege separation directory
    folder.mkdir(parents=True, exist_ok=True)
    user = getpass.getuser()
    host_key, client_key = folder / "host_ed25519", folder / "client_ed25519"
    for key in (host_key, client_key):
        if not key.exists():
            subprocess.run([keygen, "-q", "-t", "ed25519", "-N", "", "-C", "slopewatch-demo", "-f", str(key)],
                           check=True, capture_output=True)
    authorized = folder / "authorized_keys"
    shutil.copyfile(f"{client_key}.pub", authorized)
    authorized.chmod(0o600)
    port = free_port()
    kind, blob = Path(f"{host_key}.pub").read_text().split()[:2]
    known_hosts = folder / "known_hosts"
    known_hosts.write_text(f"[127.0.0.1]:{port} {kind} {blob}\n")
    config = folder / "sshd_config"
    config.write_text(f"""Port {port}
ListenAddress 127.0.0.1
HostKey {host_key}
PidFile {folder / "sshd.pid"}
AuthorizedKeysFile {authorized}
AllowUsers {user}
PermitRootLogin prohibit-password
PasswordAuthentication no
KbdInteractiveAuthentication no
UsePAM no
StrictModes no
AllowTcpForwarding no
X11Forwarding no
Subsystem sftp internal-sftp -P symlink,hardlink
LogLevel ERROR
""")
    log_path = folder / "sshd.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([sshd_bin, "-D", "-e", "-f", str(config)], stdin=subprocess.DEVNULL, stderr=log)
    sshd = LocalSshd(port, user, client_key, known_hosts, proc)
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            lines = log_path.read_text(errors="replace").strip().splitlines()
            return None, f"sshd exited: {lines[-1] if lines else f'status {proc.returncode}'}"
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                break
        time.sleep(0.05)
    else:
        sshd.stop()
        return None, "sshd did not listen within 10 s"
    try:
        _check(sshd, inbox)
    except Exception as exc:  # any failure means: use the folder transport instead, and say why
        sshd.stop()
        return None, f"SFTP check against the local sshd failed: {type(exc).__name__}: {exc}"
    return sshd, f"SFTP through a local OpenSSH sshd on 127.0.0.1:{port} (user {user}, pinned host key)"
