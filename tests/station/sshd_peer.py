"""A throwaway OpenSSH sshd on loopback with a per-station chroot (internal-sftp), as PLATFORM-NOTES says."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from server.demo.mailsink import free_port
from server.demo.sftp import stop_process

USER = "swstation"


@dataclass
class SshdPeer:
    """A running sshd: where to connect and which files pin the keys."""

    port: int
    chroot: Path
    inbox: Path
    client_key: Path
    host_pub: str
    workdir: Path
    proc: subprocess.Popen[bytes]

    def known_hosts(self, port: int | None = None, path: Path | None = None) -> Path:
        """A known_hosts file pinning the host key for 127.0.0.1:port."""
        path = path or self.workdir / f"known_hosts-{port or self.port}"
        kind, key = self.host_pub.split()[:2]
        path.write_text(f"[127.0.0.1]:{port or self.port} {kind} {key}\n")
        return path

    def stop(self) -> None:
        """Stop sshd."""
        stop_process(self.proc)


def why_unavailable() -> str | None:
    """None when a root sshd with chroot can be started here, else the reason."""
    if shutil.which("sshd") is None and not Path("/usr/sbin/sshd").exists():
        return "openssh-server is not installed (apt-get install -y openssh-server)"
    if os.geteuid() != 0:
        return "sshd with ChrootDirectory needs root"
    if shutil.which("unshare") is None:
        return "unshare (util-linux) is missing"
    return None


def _ensure_user() -> None:
    if subprocess.run(["id", USER], capture_output=True).returncode != 0:
        subprocess.run(["useradd", "-M", "-d", "/nonexistent", "-s", "/usr/sbin/nologin", USER], check=True,
                       capture_output=True)
    subprocess.run(["usermod", "-p", "*", USER], check=True, capture_output=True)  # locked '!' is refused


def start_sshd(workdir: Path) -> SshdPeer:
    """Start sshd -D in a private mount namespace where the chroot folder is bind-mounted on /mnt."""
    _ensure_user()
    Path("/run/sshd").mkdir(mode=0o755, exist_ok=True)
    workdir.mkdir(parents=True, exist_ok=True)
    os.chmod(workdir, 0o755)
    chroot = workdir / "chroot"
    chroot.mkdir(mode=0o755)
    os.chmod(chroot, 0o755)
    inbox = chroot / "inbox"
    inbox.mkdir()
    shutil.chown(inbox, USER, USER)
    (inbox / "receipts").mkdir(mode=0o755)
    host_key = workdir / "host_ed25519"
    client_key = workdir / "client_ed25519"
    for key in (host_key, client_key):
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(key)], check=True)
    auth = workdir / "authorized_keys"
    shutil.copyfile(f"{client_key}.pub", auth)
    os.chmod(auth, 0o644)
    port = free_port()
    cfg = workdir / "sshd_config"
    cfg.write_text(f"""Port {port}
ListenAddress 127.0.0.1
HostKey {host_key}
PidFile {workdir}/sshd.pid
PasswordAuthentication no
KbdInteractiveAuthentication no
UsePAM no
StrictModes no
AuthorizedKeysFile {auth}
Subsystem sftp internal-sftp
LogLevel ERROR
Match User {USER}
    ChrootDirectory /mnt
    ForceCommand internal-sftp
    AllowTcpForwarding no
    X11Forwarding no
""")
    sshd = shutil.which("sshd") or "/usr/sbin/sshd"
    with open(workdir / "sshd.log", "wb") as log:
        proc = subprocess.Popen(
            ["unshare", "-m", "--propagation", "private", "sh", "-c",
             f"mount --bind {chroot} /mnt && exec {sshd} -D -e -f {cfg}"],
            stderr=log,
        )
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"sshd exited: {(workdir / 'sshd.log').read_text()}")
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                break
        time.sleep(0.05)
    else:
        proc.kill()
        raise RuntimeError("sshd did not listen within 10 s")
    host_pub = Path(f"{host_key}.pub").read_text()
    return SshdPeer(port, chroot, inbox, client_key, host_pub, workdir, proc)
