"""Deploy files and the `slopewatch server` commands, run as an operator would."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from datetime import timedelta
from pathlib import Path

import httpx
import pytest

from server.context import ServerContext
from shared.cli import main
from shared.config import load_config
from shared.config.server import ServerConfig
from tests.server.factory import STATIONS, T0, site_text, upload_pair
from tests.support.peers import require_peer

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy" / "server"


def test_example_server_toml_is_valid() -> None:
    config = load_config(DEPLOY / "server.example.toml", ServerConfig)
    assert config.ingest.station_subdir == "inbox" and config.alerts.smtp.starttls
    assert config.alerts.rules[0].confirm_epochs == 2


def test_sshd_accepts_the_match_block(tmp_path: Path) -> None:
    sshd = shutil.which("sshd") or ("/usr/sbin/sshd" if os.path.exists("/usr/sbin/sshd") else None)
    require_peer(sshd is not None, "OpenSSH sshd")
    assert sshd is not None
    key = tmp_path / "host_key"
    subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(key)], check=True)
    cfg = tmp_path / "sshd_config"
    cfg.write_text(f"HostKey {key}\nListenAddress 127.0.0.1\nPort 2\nUsePAM no\nSubsystem sftp internal-sftp\n"
                   f"PidFile {tmp_path / 'pid'}\n" + (DEPLOY / "sshd-slopewatch.conf").read_text())
    result = subprocess.run([sshd, "-t", "-f", str(cfg)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    extended = subprocess.run([sshd, "-T", "-f", str(cfg), "-C", "user=box-left,host=x,addr=127.0.0.1"],
                              capture_output=True, text=True)
    assert extended.returncode == 0, extended.stderr
    assert "passwordauthentication yes" in extended.stdout  # no Match for a user outside the group


def _cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(["server", *args])
    out, err = capsys.readouterr()
    return code, out, err


def test_init_token_ingest_status(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    site = tmp_path / "site.toml"
    site.write_text(site_text())
    data = tmp_path / "srv"
    code, out, _ = _cli(["init", "--data-dir", str(data), "--site", str(site), "--recipient", "a@example.org"],
                        capsys)
    assert code == 0
    config = json.loads(out)["config"]
    assert _cli(["init", "--data-dir", str(data), "--site", str(site)], capsys)[0] == 1
    code, out, _ = _cli(["token", "create", "--name", "ops", "--role", "admin", "--config", config], capsys)
    assert code == 0 and json.loads(out)["token"].startswith("swa_")
    code, out, _ = _cli(["token", "list", "--config", config], capsys)
    assert [t["name"] for t in json.loads(out)["tokens"]] == ["ops"] and "token" not in out.split('"ops"')[1]
    ctx = ServerContext.open(config)
    upload_pair(ctx, T0, 0)
    ctx.close()
    code, out, _ = _cli(["ingest", "--config", config], capsys)
    report = json.loads(out)
    assert code == 0 and len(report["stored"]) == 2 and report["new_epochs"] == [1]
    code, out, _ = _cli(["process", "--config", config], capsys)
    # the default measuring chain on the test site (noise pictures, cameras without orientation): refused
    # once, with the reason (tests/server/test_fresh_install.py runs the defaults on the twin)
    assert code == 0 and json.loads(out)["outcomes"] == ["rejected"]
    code, _, err = _cli(["reference", "promote", "--epoch", "1", "--config", config], capsys)
    assert code == 1 and "is rejected" in err
    code, out, _ = _cli(["status", "--config", config], capsys)
    status = json.loads(out)
    assert status["captures"] == 2 and status["epochs"] == {"rejected": 1} and status["quarantined"] == 0
    assert status["comparison"]["reference"] is None and "no complete epoch" in status["comparison"]["why"]
    code, out, _ = _cli(["db-upgrade", "--config", config], capsys)
    assert code == 0 and json.loads(out)["to"] == json.loads(out)["head"]


def test_bad_config_names_the_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "server.toml"
    cfg.write_text('data_dir = "/tmp/x"\n[ingest]\npoll_intervall_s = 3\n')
    code, _, err = _cli(["status", "--config", str(cfg)], capsys)
    assert code == 1 and "ingest.poll_intervall_s" in err and "unknown key" in err
    code, _, err = _cli(["reference", "promote", "--epoch", "5", "--config", str(tmp_path / "missing.toml")],
                        capsys)
    assert code == 1 and "cannot read" in err


@pytest.mark.slow
def test_serve_runs_api_ingest_queue_and_scheduler(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    site = tmp_path / "site.toml"
    site.write_text(site_text())
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    assert _cli(["init", "--data-dir", str(tmp_path / "srv"), "--site", str(site), "--port", str(port)],
                capsys)[0] == 0
    config = str(tmp_path / "srv" / "server.toml")
    _, out, _ = _cli(["token", "create", "--name", "r", "--config", config], capsys)
    token = json.loads(out)["token"]
    ctx = ServerContext.open(config)
    text = Path(config).read_text().replace("poll_interval_s = 2.0", "poll_interval_s = 0.2", 1)
    Path(config).write_text(text)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    with open(tmp_path / "serve.log", "wb") as log:
        proc = subprocess.Popen([sys.executable, "-c", "import sys; from shared.cli import main; sys.exit(main())",
                                 "server", "serve", "--config", config, "--workers", "1"], env=env,
                                stdout=log, stderr=log)
    try:
        upload_pair(ctx, T0, 0)
        upload_pair(ctx, T0 + timedelta(hours=1), 1)
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 40
        health: dict[str, object] = {}
        while time.monotonic() < deadline:
            try:
                health = httpx.get(f"{url}/health", timeout=2).json()
                if health.get("queue") == {"done": 2}:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        assert health.get("queue") == {"done": 2}, (tmp_path / "serve.log").read_text()[-3000:]
        page = httpx.get(f"{url}/api/v1/epochs", headers={"Authorization": f"Bearer {token}"}).json()
        # the default chain refuses the test site's noise pictures (cameras without orientation) once each
        assert page["total"] == 2 and {e["state"] for e in page["items"]} == {"rejected"}
        assert all("has no [cameras.left.orientation]" in e["reason"] for e in page["items"]), page["items"]
        assert (ctx.paths.station_inbox(STATIONS["left"]) / "receipts").is_dir()
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
        ctx.close()
    assert proc.returncode == 0
