"""The demo's way of running the server: BackgroundServer in-process, stages registered in this process."""

from __future__ import annotations

import socket
import time
from datetime import timedelta
from pathlib import Path

import httpx
from aiosmtpd.controller import Controller

from server.processing.stages import register_stage
from server.service import BackgroundServer, init_server
from server.tokens import create_token
from tests.server.factory import T0, site_text, upload_pair
from tests.server.test_alerts_mail import RULES, Inbox, accelerating_lobe


def _port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def test_background_server_ingests_processes_alerts_and_mails(tmp_path: Path) -> None:
    register_stage("bg_lobe", accelerating_lobe, replace=True)
    site = tmp_path / "site.toml"
    site.write_text(site_text())
    smtp_port, api_port = _port(), _port()
    config = init_server(tmp_path / "srv", site, recipients=["hazard@example.org"], smtp_port=smtp_port,
                         stages=["verify", "bg_lobe"], listen_port=api_port,
                         ingest={"poll_interval_s": 0.1}, alerts={"rules": RULES, "evaluate_interval_s": 3600})
    inbox = Inbox()
    controller = Controller(inbox, hostname="127.0.0.1", port=smtp_port)
    controller.start()
    try:
        with BackgroundServer(config, workers=0) as srv:
            token = create_token(srv.ctx, "demo", "read")
            for i in range(5):
                upload_pair(srv.ctx, T0 + timedelta(hours=6 * i), i)
            deadline = time.monotonic() + 40
            subjects: list[str] = []
            while time.monotonic() < deadline:
                subjects = [m["Subject"] for m in inbox.messages]
                if any("ALERT" in s and "movement" in s for s in subjects):
                    break
                time.sleep(0.1)
            assert any("ALERT" in s and "movement" in s for s in subjects), subjects
            latest = httpx.get(f"{srv.url}/api/v1/displacement/latest",
                               headers={"Authorization": f"Bearer {token}"}).json()
            assert latest["epoch_id"] == 5 and latest["links"]["png"].endswith("displacement.png")
    finally:
        controller.stop()
