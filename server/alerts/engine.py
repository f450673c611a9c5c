"""One alert round: observations from the database, the pure decision, state and outbox written back."""

from __future__ import annotations

import uuid
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.alerts.decision import AlertState, Notice, Observation, Policy, decide
from server.alerts.events import Transition, transitions
from server.alerts.rules import MOVEMENT_GROUP, health_observations, threshold_observations
from server.context import ServerContext, now_utc
from server.db.models import Alert, AlertEvent, Epoch, Notification, Product
from server.db.session import transaction
from shared.log import get_logger

log = get_logger("server.alerts")


def policy_of(ctx: ServerContext) -> Policy:
    """The notification policy from server.toml."""
    a = ctx.config.alerts
    return Policy(repeat_interval_s=a.repeat_interval_s, send_resolved=a.send_resolved,
                  inhibit=tuple((i.source, i.target) for i in a.inhibit))


def _load_states(session: Session) -> tuple[dict[str, AlertState], dict[str, Alert]]:
    rows = {r.key: r for r in session.scalars(select(Alert)).all()}
    states = {key: AlertState(rule=r.rule, subject=r.subject, group=r.group, active=r.active, level=r.level,
                              history=tuple(r.history.get("levels", [])), value=r.value, message=r.message,
                              first_seen_at=r.first_seen_at, last_change_at=r.last_change_at,
                              notified_at=r.notified_at, notified_level=r.notified_level,
                              resolved_at=r.resolved_at)
              for key, r in rows.items()}
    return states, rows


def _save_states(session: Session, states: dict[str, AlertState], rows: dict[str, Alert]) -> None:
    for key, s in states.items():
        row = rows.get(key)
        if row is None:
            row = Alert(key=key, rule=s.rule, subject=s.subject)
            session.add(row)
            rows[key] = row
        row.group, row.active, row.level, row.history = s.group, s.active, s.level, {"levels": list(s.history)}
        row.value, row.message, row.first_seen_at, row.last_change_at = s.value, s.message, s.first_seen_at, \
            s.last_change_at
        row.notified_at, row.notified_level, row.resolved_at = s.notified_at, s.notified_level, s.resolved_at


def _attachment(ctx: ServerContext, session: Session) -> str | None:
    """The newest displacement PNG of a processed epoch, relative to the data dir."""
    row = session.scalar(select(Product).join(Epoch, Epoch.id == Product.epoch_id)
                         .where(Product.kind == "png", Product.name.like("%displacement%"))
                         .order_by(Epoch.t_utc.desc(), Product.id.desc()).limit(1))
    return row.path if row is not None else None


def compose(ctx: ServerContext, notice: Notice, now: datetime) -> tuple[str, str]:
    """Subject and plain-text body of a notice, with the numbers."""
    site = ctx.site.site_id
    level = (notice.level or "resolved").upper()
    what = {"first": "new alert", "escalated": "alert escalated", "update": "new alert in group",
            "repeat": "still active", "resolved": "resolved"}[notice.kind]
    subject = f"[slopewatch {site}] {level}: {what} ({notice.group}, {len(notice.active)} active)"
    changed = dict(notice.changes)
    lines = [f"Site {site}, group {notice.group}: {what}.", f"Time (UTC): {now.strftime('%Y-%m-%d %H:%M:%S')}", ""]
    if notice.active:
        lines.append("Active alerts:")
        for s in notice.active:
            mark = f"  [{changed[s.key]}]" if s.key in changed else ""
            since = s.first_seen_at.strftime("%Y-%m-%d %H:%M") if s.first_seen_at else "?"
            lines.append(f"  {(s.level or '').upper():<9} {s.rule} / {s.subject}: {s.message} (since {since} UTC)"
                         f"{mark}")
    if notice.resolved:
        lines.append("Resolved:")
        lines += [f"  {s.rule} / {s.subject}: {s.message}" for s in notice.resolved]
    lines += ["", f"API: http://{ctx.config.listen_host}:{ctx.config.listen_port}/api/v1/alerts", ""]
    return subject, "\n".join(lines)


def evaluate(ctx: ServerContext, now: datetime | None = None, *, health: bool = True) -> list[int]:
    """Evaluate threshold rules for each newly processed epoch (in time order) and, optionally, station health.

    Returns the ids of the notifications queued in the outbox.
    """
    now = now or now_utc()
    policy = policy_of(ctx)
    queued: list[int] = []
    with transaction(ctx.sessions) as session:
        states, rows = _load_states(session)
        rounds: list[list[Observation]] = []
        epochs = session.scalars(select(Epoch).where(Epoch.state == "done", Epoch.alerts_done.is_(False))
                                 .order_by(Epoch.t_utc)).all()
        for epoch in epochs:
            rounds.append(threshold_observations(session, ctx.config.alerts, ctx.site, epoch.id))
            epoch.alerts_done = True
        if health:
            rounds.append(health_observations(session, ctx.config.alerts, ctx.site, now))
        if not rounds:
            rounds.append([])  # nothing new observed: still a round, so that repeats go out
        notices: list[Notice] = []
        changes: list[tuple[Transition, int]] = []
        for observations in rounds:
            before = states
            states, round_notices = decide(observations, states, policy, now)
            changes += [(t, len(notices) + t.notice if t.notice is not None else -1)
                        for t in transitions(before, states, round_notices)]
            notices += round_notices
        _save_states(session, states, rows)
        attachment = _attachment(ctx, session)
        notification_ids: list[int] = []
        for notice in notices:
            subject, body = compose(ctx, notice, now)
            row = Notification(
                group=notice.group, kind=notice.kind, subject=subject, body=body,
                recipients={"to": list(ctx.config.alerts.recipients)},
                attachment_path=attachment if notice.group == MOVEMENT_GROUP else None,
                alert_keys={"changes": [list(c) for c in notice.changes],
                            "active": [s.key for s in notice.active]},
                message_id=f"<{uuid.uuid4().hex}@slopewatch.{ctx.site.site_id}>",
                created_at=now, next_attempt_at=now, attempts=0)
            session.add(row)
            session.flush()
            queued.append(row.id)
            notification_ids.append(row.id)
            log.info("notification_queued", id=row.id, group=notice.group, kind=notice.kind)
        _record_events(session, changes, notification_ids, now)
    return queued


def _record_events(session: Session, changes: list[tuple[Transition, int]], notification_ids: list[int],
                   now: datetime) -> None:
    """One alert_events row per transition, linked to the e-mail that told of it."""
    for t, notice in changes:
        s = t.state
        session.add(AlertEvent(alert_key=t.key, rule=s.rule, subject=s.subject, group=s.group, kind=t.kind,
                               level=s.level, value=s.value, message=s.message, at_utc=now,
                               notification_id=notification_ids[notice] if notice >= 0 else None))
