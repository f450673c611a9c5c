"""Alerts end to end: rules on stored series, outbox, e-mail through a real aiosmtpd server (AUTH, STARTTLS)."""

from __future__ import annotations

import datetime as dt
import email
import ipaddress
import socket
import ssl
from collections.abc import Iterator
from email.message import Message
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from aiosmtpd.controller import Controller
from aiosmtpd.smtp import AuthResult
from sqlalchemy import select

from server.alerts.engine import evaluate
from server.context import ServerContext
from server.db.models import Alert, Notification, Station, Telemetry
from server.db.session import transaction
from server.ingest.watcher import InboxWatcher
from server.mail import send_pending
from server.pairing import pair_pending
from server.processing.stages import EpochContext, ProductOut, SeriesOut, StageResult, register_stage
from server.processing.worker import process_available
from shared.fsutil import atomic_write_bytes
from tests.server.factory import T0, make_server, upload_pair


def accelerating_lobe(ctx: EpochContext) -> StageResult:
    """Displacement grows with the square of the epoch number; writes a displacement PNG."""
    d = 0.002 * ctx.epoch_id ** 2
    ctx.product_dir.mkdir(parents=True, exist_ok=True)
    ok, png = cv2.imencode(".png", np.full((8, 8), int(min(255, d * 2000)), np.uint8))
    assert ok
    path = ctx.product_dir / "displacement.png"
    atomic_write_bytes(path, png.tobytes())
    return StageResult(qc={"max_m": d}, products=[ProductOut("displacement.png", path, "png")],
                       series=[SeriesOut("p1", d, zone="lobe"), SeriesOut("p2", d / 4, zone="lobe")])


register_stage("test_lobe", accelerating_lobe, replace=True)

RULES = [{"name": "p1_disp", "quantity": "displacement", "point": "p1", "attention": 0.005, "alert": 0.01,
          "alarm": 0.05, "confirm_epochs": 2}]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class Inbox:
    """aiosmtpd handler keeping every message."""

    def __init__(self) -> None:
        self.messages: list[Message] = []

    async def handle_DATA(self, server: Any, session: Any, envelope: Any) -> str:
        self.messages.append(email.message_from_bytes(envelope.content))
        return "250 OK"


def _auth(server: Any, session: Any, envelope: Any, mechanism: str, data: Any) -> AuthResult:
    ok = data.login == b"slope" and data.password == b"s3cret"
    return AuthResult(success=ok, handled=False)


def _cert(folder: Path) -> tuple[Path, Path]:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "127.0.0.1")])
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(days=1))
            .not_valid_after(now + dt.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), False)
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), True)
            .sign(key, hashes.SHA256()))
    cert_path, key_path = folder / "cert.pem", folder / "key.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
    return cert_path, key_path


@pytest.fixture
def smtp_port() -> int:
    return free_port()


@pytest.fixture
def mail_server(smtp_port: int) -> Iterator[Inbox]:
    inbox = Inbox()
    controller = Controller(inbox, hostname="127.0.0.1", port=smtp_port, authenticator=_auth,
                            auth_require_tls=False)
    controller.start()
    try:
        yield inbox
    finally:
        controller.stop()


def _server(tmp: Path, url: str, port: int, **smtp: Any) -> ServerContext:
    pw = tmp / "smtp-password"
    pw.write_text("s3cret\n")
    return make_server(tmp, url, processing={"stages": ["test_lobe"]},
                       alerts={"rules": RULES, "recipients": ["hazard@example.org"], "repeat_interval_s": 7200,
                               "smtp": {"host": "127.0.0.1", "port": port, "username": "slope",
                                        "password_file": str(pw), "retry_s": 0.0, "timeout_s": 5.0,
                                        "allow_plaintext_login": True, **smtp}})


def _run_epochs(ctx: ServerContext, n: int) -> None:
    for i in range(n):
        upload_pair(ctx, T0 + dt.timedelta(hours=6 * i), i)
    InboxWatcher(ctx).run_once()
    pair_pending(ctx)
    assert process_available(ctx) == ["done"] * n


def test_accelerating_lobe_mails_first_and_escalations(tmp_path: Path, db_url: str, smtp_port: int,
                                                        mail_server: Inbox) -> None:
    ctx = _server(tmp_path, db_url, smtp_port)
    _run_epochs(ctx, 6)
    now = T0 + dt.timedelta(hours=31)
    queued = evaluate(ctx, now, health=False)
    assert len(queued) == 3
    report = send_pending(ctx, now)
    assert report.sent == queued and report.error is None
    subjects = [m["Subject"] for m in mail_server.messages]
    assert "ATTENTION: new alert" in subjects[0]
    assert "ALERT: alert escalated" in subjects[1] and "ALARM: alert escalated" in subjects[2]
    last = mail_server.messages[2]
    body = next(p for p in last.walk() if p.get_content_type() == "text/plain").get_payload(decode=True)
    assert b"displacement +0.0720 m at point p1" in body
    png = [p for p in last.walk() if p.get_content_type() == "image/png"]
    assert len(png) == 1 and png[0].get_payload(decode=True).startswith(b"\x89PNG")
    assert last["To"] == "hazard@example.org"
    with ctx.sessions() as s:
        alert = s.scalars(select(Alert)).one()
        assert alert.active and alert.level == "alarm" and alert.value == pytest.approx(0.072)
    assert evaluate(ctx, now + dt.timedelta(minutes=5), health=False) == []
    [repeat] = evaluate(ctx, now + dt.timedelta(hours=2, minutes=1), health=False)
    with ctx.sessions() as s:
        row = s.get(Notification, repeat)
        assert row is not None and row.kind == "repeat" and "ALARM: still active" in row.subject
    assert evaluate(ctx, now + dt.timedelta(hours=3), health=False) == []
    ctx.close()


def test_mail_waits_while_smtp_is_down_and_goes_out_exactly_once(tmp_path: Path, smtp_port: int) -> None:
    ctx = _server(tmp_path, f"sqlite:///{tmp_path / 's.db'}", smtp_port)
    _run_epochs(ctx, 3)
    now = T0 + dt.timedelta(hours=13)
    [nid] = evaluate(ctx, now, health=False)
    down = send_pending(ctx, now)
    assert down.sent == [] and down.failed == [nid] and down.error
    with ctx.sessions() as s:
        row = s.get(Notification, nid)
        assert row is not None and row.sent_at is None and row.attempts == 1 and row.last_error
    inbox = Inbox()
    controller = Controller(inbox, hostname="127.0.0.1", port=smtp_port, authenticator=_auth,
                            auth_require_tls=False)
    controller.start()
    try:
        assert send_pending(ctx, now + dt.timedelta(minutes=1)).sent == [nid]
        assert send_pending(ctx, now + dt.timedelta(minutes=2)).sent == []
        assert len(inbox.messages) == 1
    finally:
        controller.stop()
    ctx.close()


class SlowInbox(Inbox):
    """Takes a while to accept each message, as a busy relay does."""

    async def handle_DATA(self, server: Any, session: Any, envelope: Any) -> str:
        import asyncio
        await asyncio.sleep(0.3)
        return await super().handle_DATA(server, session, envelope)


def test_two_senders_at_once_send_each_message_once(tmp_path: Path, db_url: str, smtp_port: int) -> None:
    """serve's scheduler and an operator's `slopewatch server alerts` may send at the same moment."""
    import threading

    ctx = _server(tmp_path, db_url, smtp_port)
    _run_epochs(ctx, 6)
    now = T0 + dt.timedelta(hours=31)
    queued = evaluate(ctx, now, health=False)
    assert len(queued) == 3
    inbox = SlowInbox()
    controller = Controller(inbox, hostname="127.0.0.1", port=smtp_port, authenticator=_auth,
                            auth_require_tls=False)
    controller.start()
    start = threading.Barrier(3)
    reports: list[Any] = []

    def sender() -> None:
        start.wait()
        reports.append(send_pending(ctx, now))

    try:
        threads = [threading.Thread(target=sender) for _ in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
    finally:
        controller.stop()
    assert sorted(i for r in reports for i in r.sent) == sorted(queued)
    assert sorted(m["Message-ID"] for m in inbox.messages) == sorted(set(m["Message-ID"] for m in inbox.messages))
    assert len(inbox.messages) == 3
    ctx.close()


def test_wrong_password_keeps_the_message(tmp_path: Path, smtp_port: int, mail_server: Inbox) -> None:
    ctx = _server(tmp_path, f"sqlite:///{tmp_path / 's.db'}", smtp_port)
    (tmp_path / "smtp-password").write_text("wrong")
    _run_epochs(ctx, 3)
    now = T0 + dt.timedelta(hours=13)
    evaluate(ctx, now, health=False)
    report = send_pending(ctx, now)
    assert report.sent == [] and "Authentication" in (report.error or "")
    assert mail_server.messages == []
    ctx.close()


def test_starttls_with_auth(tmp_path: Path, smtp_port: int) -> None:
    cert, key = _cert(tmp_path)
    tls = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    tls.load_cert_chain(cert, key)
    inbox = Inbox()
    controller = Controller(inbox, hostname="127.0.0.1", port=smtp_port, authenticator=_auth,
                            tls_context=tls, require_starttls=True)
    controller.start()
    try:
        ctx = _server(tmp_path, f"sqlite:///{tmp_path / 's.db'}", smtp_port, starttls=True, ca_file=str(cert))
        _run_epochs(ctx, 3)
        now = T0 + dt.timedelta(hours=13)
        evaluate(ctx, now, health=False)
        assert len(send_pending(ctx, now).sent) == 1
        assert len(inbox.messages) == 1
        ctx.close()
    finally:
        controller.stop()


def test_station_health_alerts_with_inhibition(tmp_path: Path) -> None:
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}",
                      alerts={"recipients": ["ops@example.org"],
                              "health": {"no_pictures_h": 2, "offline_h": 12, "battery_low_v": 11.8}})
    _run_epochs(ctx, 1)
    with transaction(ctx.sessions) as s:
        s.add(Telemetry(station_id="box-right", t_utc=T0 + dt.timedelta(hours=4), source="telemetry",
                        battery_v=11.2, box_temperature_c=75.0))
    # 5 h after the pictures: both stations lack pictures; box-right is still talking (telemetry)
    evaluate(ctx, T0 + dt.timedelta(hours=5))
    with ctx.sessions() as s:
        active = {a.key for a in s.scalars(select(Alert).where(Alert.active.is_(True))).all()}
        notes = {n.group: n for n in s.scalars(select(Notification)).all()}
    assert active == {"no_pictures/box-left", "no_pictures/box-right", "battery_low/box-right",
                      "temperature/box-right"}
    assert "battery 11.20 V" in notes["station:box-right"].body
    # 20 h later: box-left silent past offline_h, so its no_pictures is muted by station_offline
    evaluate(ctx, T0 + dt.timedelta(hours=25))
    with ctx.sessions() as s:
        latest = s.scalars(select(Notification).where(Notification.group == "station:box-left")
                           .order_by(Notification.id.desc())).first()
        assert s.get(Station, "box-left") is not None
    assert latest is not None and latest.kind == "update"
    assert "station_offline" in latest.body and "no_pictures" not in latest.body.split("Active alerts:")[1]
    ctx.close()


def test_nothing_is_sent_without_recipients(tmp_path: Path) -> None:
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}", processing={"stages": ["test_lobe"]},
                      alerts={"rules": RULES, "smtp": {"port": free_port(), "timeout_s": 1.0}})
    _run_epochs(ctx, 3)
    assert len(evaluate(ctx, T0 + dt.timedelta(hours=13), health=False)) == 1
    report = send_pending(ctx)
    assert report.sent == [] and report.failed == [] and report.error is None
    ctx.close()
