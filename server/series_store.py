"""Time series of virtual-point displacement: store a value, estimate velocity and acceleration with sigmas."""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Sequence
from datetime import datetime

import numpy as np
from sqlalchemy import select, text
from sqlalchemy.orm import Session

from server.db.models import SeriesValue
from server.pipeline.series import DEFAULT_WINDOW_DAYS, kinematics_at
from server.processing.stages import SeriesOut

SECONDS_PER_DAY = 86_400.0
NOTE_CHARS = 200  # SeriesValue.kinematics_note
LOCK_CLASS = 0x5357  # the first key of the series' advisory locks ("SW"), so that other users' locks differ


def lock_points(session: Session, point_ids: Iterable[str]) -> None:
    """Serialise the writers of these points' series until the transaction ends.

    Storing a value re-estimates its neighbours in the window: two workers writing one point's series at
    once (a live epoch and a reprocessed one) would each update rows the other deletes or has not seen
    (StaleDataError, or estimates missing a value). On PostgreSQL a transaction-scoped advisory lock per point,
    taken in sorted order (no deadlock); SQLite's writers are serialised already (BEGIN IMMEDIATE).
    """
    if session.get_bind().dialect.name != "postgresql":
        return
    for point_id in sorted(set(point_ids)):
        key = int.from_bytes(hashlib.sha256(point_id.encode()).digest()[:4], "big", signed=True)
        session.execute(text("SELECT pg_advisory_xact_lock(:cls, :key)"), {"cls": LOCK_CLASS, "key": key})


def add_series_values(session: Session, epoch_id: int, t_utc: datetime, values: Sequence[SeriesOut],
                      window_days: float = DEFAULT_WINDOW_DAYS) -> None:
    """Store each point's displacement, then re-estimate the kinematics of the epochs whose window holds it."""
    lock_points(session, [v.point_id for v in values])
    for value in values:
        old = session.scalar(select(SeriesValue).where(SeriesValue.point_id == value.point_id,
                                                       SeriesValue.epoch_id == epoch_id))
        if old is not None:
            session.delete(old)
            session.flush()
        session.add(SeriesValue(point_id=value.point_id, zone=value.zone, epoch_id=epoch_id, t_utc=t_utc,
                                dx_m=value.dx_m, dy_m=value.dy_m, dz_m=value.dz_m,
                                displacement_m=value.displacement_m))
        session.flush()
        update_kinematics(session, value.point_id, t_utc, window_days)


def update_kinematics(session: Session, point_id: str, around: datetime,
                      window_days: float = DEFAULT_WINDOW_DAYS) -> int:
    """Velocity, acceleration and sigmas (server.pipeline.series.kinematics_at on |dF|) of the point's values
    within window_days of `around`: the only ones a value at that time can change. Returns how many were set.

    Each epoch gets the estimate from all values known now, so the newest epoch (the one the alert rules read)
    is fitted on the last window_days and earlier ones are refined as later epochs arrive.
    """
    rows = list(session.scalars(select(SeriesValue).where(SeriesValue.point_id == point_id)
                                .order_by(SeriesValue.t_utc, SeriesValue.id)
                                .execution_options(populate_existing=True)).all())  # as committed now
    if not rows:
        return 0
    t0 = rows[0].t_utc
    t = np.array([(r.t_utc - t0).total_seconds() / SECONDS_PER_DAY for r in rows])
    y = np.array([r.displacement_m for r in rows], dtype=np.float64)
    at = (around - t0).total_seconds() / SECONDS_PER_DAY
    changed = 0
    for row, ti in zip(rows, t, strict=True):
        if abs(ti - at) > window_days:
            continue
        est = kinematics_at(t, y, float(ti), None, window_days)
        row.velocity_m_per_day, row.velocity_sigma_m_per_day = est.velocity_m_per_day, est.velocity_sigma_m_per_day
        row.acceleration_m_per_day2 = est.acceleration_m_per_day2
        row.acceleration_sigma_m_per_day2 = est.acceleration_sigma_m_per_day2
        row.kinematics_note = None if est.note is None else est.note[:NOTE_CHARS]
        changed += 1
    return changed
