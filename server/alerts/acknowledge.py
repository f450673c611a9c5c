"""An operator's acknowledgement of an active alert: an alert_events row of kind 'acknowledged'."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import select

from server.context import ServerContext, now_utc
from server.db.models import Alert, AlertEvent
from server.db.session import transaction
from shared.errors import SlopewatchError


def acknowledge(ctx: ServerContext, key: str, operator: str, comment: str, now: datetime | None = None) -> int:
    """Record that `operator` acknowledged the active alert `key` with a comment; returns the event id."""
    with transaction(ctx.sessions) as session:
        alert = session.scalar(select(Alert).where(Alert.key == key))
        if alert is None:
            raise SlopewatchError(f"alert {key!r} does not exist")
        if not alert.active:
            raise SlopewatchError(f"alert {key!r} is not active (resolved at {alert.resolved_at})")
        event = AlertEvent(alert_key=key, rule=alert.rule, subject=alert.subject, group=alert.group,
                           kind="acknowledged", level=alert.level, value=alert.value, message=alert.message,
                           at_utc=now or now_utc(), operator=operator, comment=comment.strip())
        session.add(event)
        session.flush()
        return int(event.id)
