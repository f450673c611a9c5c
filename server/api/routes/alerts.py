"""Alerts and the notification outbox."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from sqlalchemy import select

from server.api.deps import AdminDep, ReadDep, SessionDep
from server.api.schemas import AlertOut, AlertsOut, ErrorResponse, NotificationOut, QuarantinedOut
from server.db.models import Alert, Notification, Quarantined

router = APIRouter(prefix="/api/v1", tags=["alerts"], responses={401: {"model": ErrorResponse}})


@router.get("/alerts", response_model=AlertsOut)
def list_alerts(session: SessionDep, _: ReadDep, active: bool | None = None,
                notifications: Annotated[int, Query(ge=0, le=1000)] = 50) -> AlertsOut:
    """Alert states (all, or only active/inactive) and the most recent notifications."""
    query = select(Alert)
    if active is not None:
        query = query.where(Alert.active.is_(active))
    alerts = session.scalars(query.order_by(Alert.key)).all()
    notes = session.scalars(select(Notification).order_by(Notification.id.desc()).limit(notifications)).all()
    return AlertsOut(
        alerts=[AlertOut(key=a.key, rule=a.rule, subject=a.subject, group=a.group, active=a.active, level=a.level,
                         value=a.value, message=a.message, first_seen_at=a.first_seen_at,
                         notified_at=a.notified_at, resolved_at=a.resolved_at) for a in alerts],
        notifications=[NotificationOut(id=n.id, group=n.group, kind=n.kind, subject=n.subject,
                                       created_at=n.created_at, sent_at=n.sent_at, attempts=n.attempts,
                                       last_error=n.last_error) for n in notes])


@router.get("/quarantine", response_model=list[QuarantinedOut], tags=["operations"],
            responses={403: {"model": ErrorResponse}})
def list_quarantine(session: SessionDep, _: AdminDep, code: Annotated[str | None, Query(max_length=32)] = None,
                    limit: Annotated[int, Query(ge=1, le=1000)] = 100) -> list[QuarantinedOut]:
    """Refused inputs, newest first, with their reason and where they are kept (admin)."""
    query = select(Quarantined)
    if code is not None:
        query = query.where(Quarantined.code == code)
    rows = session.scalars(query.order_by(Quarantined.id.desc()).limit(limit)).all()
    return [QuarantinedOut(id=q.id, station_folder=q.station_id, files=q.file_name, code=q.code, reason=q.reason,
                           path=q.path, at_utc=q.at_utc) for q in rows]
