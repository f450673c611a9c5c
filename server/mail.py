"""E-mail out of the outbox with smtplib (STARTTLS, implicit TLS, AUTH); each message is sent exactly once."""

from __future__ import annotations

import smtplib
import ssl
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from email.message import EmailMessage
from email.utils import format_datetime
from pathlib import Path

from sqlalchemy import select, update

from server.context import ServerContext, now_utc
from server.db.models import Notification
from server.db.session import transaction
from shared.config.server import SmtpSection
from shared.errors import SlopewatchError
from shared.log import get_logger

log = get_logger("server.mail")
CLAIM_S = 300.0  # a sender that died mid-pass leaves its messages claimed this long, then they are retried


@dataclass
class SendReport:
    """What one outbox pass did."""

    sent: list[int] = field(default_factory=list)
    failed: list[int] = field(default_factory=list)
    error: str | None = None


def build_message(row: Notification, sender: str, attachment: Path | None) -> EmailMessage:
    """A plain-text e-mail with the displacement PNG attached when there is one."""
    msg = EmailMessage()
    msg["From"] = sender
    msg["To"] = ", ".join(row.recipients.get("to", []))
    msg["Subject"] = row.subject
    msg["Message-ID"] = row.message_id
    msg["Date"] = format_datetime(row.created_at)
    msg.set_content(row.body)
    if attachment is not None and attachment.is_file():
        msg.add_attachment(attachment.read_bytes(), maintype="image", subtype="png", filename=attachment.name)
    return msg


def _password(cfg: SmtpSection) -> str | None:
    if cfg.password_file is None:
        return None
    try:
        return Path(cfg.password_file).read_text().strip()
    except OSError as exc:
        raise SlopewatchError(f"smtp.password_file {cfg.password_file}: {exc.strerror}") from None


def _tls_context(cfg: SmtpSection) -> ssl.SSLContext:
    return ssl.create_default_context(cafile=cfg.ca_file)


def open_smtp(cfg: SmtpSection) -> smtplib.SMTP:
    """Connect, upgrade with STARTTLS when asked and log in when a user is configured (never in clear unless
    smtp.allow_plaintext_login says so)."""
    if cfg.username and not (cfg.ssl or cfg.starttls) and not cfg.allow_plaintext_login:
        raise SlopewatchError(f"alerts.smtp: username {cfg.username!r} is set but neither ssl nor starttls is: "
                              "the password would cross the network in clear; set starttls = true (or ssl = "
                              "true), or allow_plaintext_login = true on a trusted link")
    client: smtplib.SMTP
    if cfg.ssl:
        client = smtplib.SMTP_SSL(cfg.host, cfg.port, timeout=cfg.timeout_s, context=_tls_context(cfg))
    else:
        client = smtplib.SMTP(cfg.host, cfg.port, timeout=cfg.timeout_s)
    try:
        client.ehlo()
        if cfg.starttls and not cfg.ssl:
            client.starttls(context=_tls_context(cfg))
            client.ehlo()
        if cfg.username:
            client.login(cfg.username, _password(cfg) or "")
    except BaseException:
        client.close()
        raise
    return client


def send_pending(ctx: ServerContext, now: datetime | None = None) -> SendReport:
    """Send every due, unsent message; on failure keep it for a later pass with backoff."""
    now = now or now_utc()
    cfg = ctx.config.alerts.smtp
    report = SendReport()
    due = []
    with transaction(ctx.sessions) as session:  # claim: a second sender (serve + `server alerts`) skips these
        for row in session.scalars(select(Notification).where(Notification.sent_at.is_(None),
                                                              Notification.next_attempt_at <= now)
                                   .order_by(Notification.id)).all():
            if not row.recipients.get("to"):
                continue
            claimed = session.execute(update(Notification).where(
                Notification.id == row.id, Notification.sent_at.is_(None),
                Notification.next_attempt_at == row.next_attempt_at).values(
                next_attempt_at=now + timedelta(seconds=CLAIM_S + cfg.timeout_s)))
            if claimed.rowcount == 1:  # type: ignore[attr-defined]
                due.append(row)
    if not due:
        return report
    client: smtplib.SMTP | None = None
    try:
        client = open_smtp(cfg)
        for row in due:
            attachment = ctx.paths.resolve(row.attachment_path) if row.attachment_path else None
            client.send_message(build_message(row, cfg.sender, attachment))
            with transaction(ctx.sessions) as session:
                stored = session.get(Notification, row.id)
                assert stored is not None
                stored.sent_at, stored.attempts, stored.last_error = now_utc(), stored.attempts + 1, None
            report.sent.append(row.id)
            log.info("mail_sent", id=row.id, subject=row.subject)
    except (OSError, smtplib.SMTPException, SlopewatchError) as exc:
        report.error = f"{type(exc).__name__}: {exc}"
        with transaction(ctx.sessions) as session:
            for row in due:
                if row.id in report.sent:
                    continue
                stored = session.get(Notification, row.id)
                assert stored is not None
                stored.attempts += 1
                stored.last_error = report.error[:2000]
                delay = cfg.retry_s * 2 ** min(stored.attempts - 1, 6)
                stored.next_attempt_at = now + timedelta(seconds=delay)
                report.failed.append(row.id)
        log.warning("mail_failed", error=report.error, waiting=len(report.failed))
    finally:
        if client is not None:
            try:
                client.quit()
            except (OSError, smtplib.SMTPException):
                client.close()
    return report
