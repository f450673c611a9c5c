"""Access hardening: wrong tokens are rate-limited per client, tokens may expire, SMTP never sends a password in
clear unless told to, times in queries are ISO 8601 only, and the deployed sftp refuses links."""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import time
from collections.abc import Iterator
from datetime import timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
from aiosmtpd.controller import Controller
from aiosmtpd.smtp import AuthResult
from sqlalchemy import inspect

from server.api.app import create_app
from server.api.deps import FailureLimiter
from server.context import ServerContext, now_utc
from server.db.migrate import downgrade, upgrade
from server.db.models import Notification
from server.db.session import transaction
from server.demo.mailsink import free_port
from server.mail import send_pending
from server.tokens import create_token, list_tokens, role_of
from shared.cli import main
from tests.server.factory import LiveServer, make_server
from tests.support.peers import require_peer

ROOT = Path(__file__).resolve().parents[2]


class Clock:
    """A hand-driven monotonic clock for the limiter."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def api(tmp_path: Path) -> Iterator[tuple[ServerContext, httpx.Client, str, Clock]]:
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}")
    token = create_token(ctx, "hazard", "read")
    app = create_app(ctx)
    clock = Clock()
    app.state.auth_failures = FailureLimiter(free=5, base_s=2.0, max_s=60.0, forget_s=600.0, clock=clock)
    with LiveServer(app) as live, httpx.Client(base_url=live.url, timeout=10.0) as client:
        yield ctx, client, token, clock
    ctx.close()


def _get(client: httpx.Client, token: str, path: str = "/api/v1/stations") -> httpx.Response:
    return client.get(path, headers={"Authorization": f"Bearer {token}"})


def test_wrong_tokens_are_slowed_down_per_client(api: tuple[ServerContext, httpx.Client, str, Clock]) -> None:
    _, client, token, clock = api
    assert _get(client, token).status_code == 200  # a hazard manager in steady use behind the same address
    codes = [_get(client, f"guess-{i}").status_code for i in range(12)]
    assert codes[:5] == [401] * 5 and set(codes[5:]) == {429}
    refused = _get(client, "guess-x")
    assert refused.status_code == 429 and refused.headers["retry-after"] == "2"
    assert "too many wrong tokens" in refused.json()["error"]["reason"]
    assert _get(client, token).status_code == 200  # a token known valid still works from that address
    clock.t += 2.5
    assert _get(client, "guess-y").status_code == 429  # sixth failure in a row: 2 s, then 4 s
    assert _get(client, "guess-z").headers["retry-after"] == "4"
    clock.t += 601
    assert _get(client, "guess-after-a-pause").status_code == 401  # forgotten after forget_s


def test_limiter_delays_double_up_to_the_cap() -> None:
    clock = Clock()
    limiter = FailureLimiter(free=2, base_s=1.0, max_s=8.0, clock=clock)
    delays = [limiter.failed("10.0.0.1") for _ in range(8)]
    assert delays == [0.0, 0.0, 1.0, 2.0, 4.0, 8.0, 8.0, 8.0]
    assert limiter.retry_after("10.0.0.1") == 8.0 and limiter.retry_after("10.0.0.2") == 0.0
    clock.t += 8.0
    assert limiter.retry_after("10.0.0.1") == 0.0
    small = FailureLimiter(max_clients=3, clock=clock)
    for i in range(10):
        small.failed(f"10.0.1.{i}")
    assert len(small._clients) == 3


def test_tokens_may_expire(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}")
    soon = now_utc() + timedelta(hours=1)
    token = create_token(ctx, "visitor", "read", expires_at=soon)
    assert role_of(ctx, token) == "read"
    from server.tokens import hash_token, role_of_hash
    assert role_of_hash(ctx, hash_token(token), now=soon + timedelta(seconds=1)) is None
    assert list_tokens(ctx)[0]["expires_at"] == soon.isoformat()
    from shared.errors import SlopewatchError
    with pytest.raises(SlopewatchError, match="future"):
        create_token(ctx, "late", "read", expires_at=now_utc() - timedelta(seconds=1))
    config = str(ctx.config_path)
    assert main(["server", "token", "create", "--name", "week", "--expires-days", "7", "--config", config]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["expires_at"] is not None and out["token"].startswith("swr_")
    for bad in ("0", "-1", "nan", "inf"):
        assert main(["server", "token", "create", "--name", f"n{bad}", "--expires-days", bad, "--config",
                     config]) == 1
        assert "--expires-days" in capsys.readouterr().err
    ctx.close()


def test_token_expiry_migration_up_and_down(tmp_path: Path, db_url: str) -> None:
    ctx = make_server(tmp_path, db_url)
    columns = {c["name"] for c in inspect(ctx.engine).get_columns("api_tokens")}
    assert "expires_at" in columns
    downgrade(ctx.engine, "0001")
    assert "expires_at" not in {c["name"] for c in inspect(ctx.engine).get_columns("api_tokens")}
    upgrade(ctx.engine)
    assert "expires_at" in {c["name"] for c in inspect(ctx.engine).get_columns("api_tokens")}
    ctx.close()


@pytest.mark.parametrize("value", ["0.5", "1", "1700000000", "-3", "yesterday", "2026-13-01T00:00:00Z"])
def test_until_and_since_take_iso_times_only(api: tuple[ServerContext, httpx.Client, str, Clock],
                                             value: str) -> None:
    _, client, token, _ = api
    for key in ("until", "since"):
        r = _get(client, token, f"/api/v1/stations/box-left/telemetry?{key}={value}")
        assert r.status_code == 422 and key in r.json()["error"]["reason"], r.text
    ok = _get(client, token, "/api/v1/stations/box-left/telemetry?until=2026-05-01T00:00:00Z")
    assert ok.status_code == 200


# -- SMTP ---------------------------------------------------------------------------------------------------

class _Recorder:
    def __init__(self) -> None:
        self.logins: list[bytes] = []
        self.messages = 0

    async def handle_DATA(self, server: Any, session: Any, envelope: Any) -> str:
        self.messages += 1
        return "250 OK"

    def auth(self, server: Any, session: Any, envelope: Any, mechanism: str, data: Any) -> AuthResult:
        self.logins.append(data.password)
        return AuthResult(success=True, handled=False)


def _queue_mail(ctx: ServerContext) -> None:
    now = now_utc()
    with transaction(ctx.sessions) as session:
        session.add(Notification(group="site", kind="first", subject="test", body="body",
                                 recipients={"to": ["hazard@example.org"]}, attachment_path=None, alert_keys={},
                                 message_id="<t1@slopewatch>", created_at=now, next_attempt_at=now, attempts=0))


@pytest.mark.parametrize("allow", [False, True])
def test_smtp_never_sends_a_password_in_clear_unless_allowed(tmp_path: Path, allow: bool) -> None:
    recorder = _Recorder()
    port = free_port()
    controller = Controller(recorder, hostname="127.0.0.1", port=port, authenticator=recorder.auth,
                            auth_require_tls=False)
    controller.start()
    try:
        (tmp_path / "pw").write_text("s3cret\n")
        ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}", alerts={"smtp": {
            "host": "127.0.0.1", "port": port, "username": "slope", "password_file": str(tmp_path / "pw"),
            "timeout_s": 5.0, "allow_plaintext_login": allow}})
        _queue_mail(ctx)
        report = send_pending(ctx)
        if allow:
            assert report.sent and recorder.logins == [b"s3cret"] and recorder.messages == 1
        else:
            assert report.sent == [] and report.failed and recorder.logins == [] and recorder.messages == 0
            assert report.error is not None and "allow_plaintext_login" in report.error
            assert "starttls" in report.error
        ctx.close()
    finally:
        controller.stop()


# -- the deployed sftp refuses links ---------------------------------------------------------------------------

def _force_command() -> str:
    text = (ROOT / "deploy" / "server" / "sshd-slopewatch.conf").read_text()
    match = re.search(r"^\s*ForceCommand\s+(internal-sftp.*)$", text, re.MULTILINE)
    assert match is not None
    return match.group(1).strip()


def test_deployed_sftp_blocks_symlink_and_hardlink_but_not_posix_rename(tmp_path: Path) -> None:
    import paramiko

    sshd = shutil.which("sshd") or ("/usr/sbin/sshd" if os.path.exists("/usr/sbin/sshd") else None)
    require_peer(sshd is not None and os.geteuid() == 0, "OpenSSH sshd (as root)")
    assert sshd is not None
    command = _force_command()
    assert re.search(r"-P\s+\S*symlink", command) and "hardlink" in command
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    command = re.sub(r"-d\s+\S+", f"-d {inbox}", command)
    keys = {}
    for name in ("host", "client"):
        keys[name] = tmp_path / name
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(keys[name])], check=True)
    port = free_port()
    Path("/run/sshd").mkdir(mode=0o755, exist_ok=True)
    cfg = tmp_path / "sshd_config"
    cfg.write_text(f"Port {port}\nListenAddress 127.0.0.1\nHostKey {keys['host']}\nPidFile {tmp_path / 'pid'}\n"
                   f"AuthorizedKeysFile {keys['client']}.pub\nPasswordAuthentication no\nUsePAM no\nStrictModes no\n"
                   f"PermitRootLogin prohibit-password\nSubsystem sftp internal-sftp\nLogLevel ERROR\n"
                   f"ForceCommand {command}\n")
    log = tmp_path / "sshd.log"
    with open(log, "wb") as stderr:
        proc = subprocess.Popen([sshd, "-D", "-e", "-f", str(cfg)], stdin=subprocess.DEVNULL, stderr=stderr)
    try:
        deadline = time.monotonic() + 10
        while True:
            assert proc.poll() is None, log.read_text()
            with socket.socket() as sock:
                if sock.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert time.monotonic() < deadline, "sshd did not listen"
            time.sleep(0.05)
        client = paramiko.SSHClient()
        client.set_missing_host_key_policy(paramiko.RejectPolicy())
        kind, key = Path(f"{keys['host']}.pub").read_text().split()[:2]
        client.get_host_keys().add(f"[127.0.0.1]:{port}", kind, paramiko.Ed25519Key(data=__import__(
            "base64").b64decode(key)))
        client.connect("127.0.0.1", port=port, username="root", key_filename=str(keys["client"]),
                       look_for_keys=False, allow_agent=False, timeout=10)
        sftp = client.open_sftp()
        with sftp.open(f"{inbox}/a.jpg.part", "wb") as handle:
            handle.write(b"picture")
        sftp.posix_rename(f"{inbox}/a.jpg.part", f"{inbox}/a.jpg")
        assert (inbox / "a.jpg").read_bytes() == b"picture"
        with pytest.raises(OSError):
            sftp.symlink("/etc/shadow", f"{inbox}/b.jpg")
        assert not os.path.lexists(inbox / "b.jpg")
        with pytest.raises(OSError):
            sftp._request(paramiko.sftp.CMD_EXTENDED, "hardlink@openssh.com", f"{inbox}/a.jpg", f"{inbox}/c.jpg")
        assert not os.path.lexists(inbox / "c.jpg")
        client.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
