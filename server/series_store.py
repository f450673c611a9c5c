"""Time series of virtual-point displacement: store a value, derive velocity and acceleration."""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.db.models import SeriesValue
from server.processing.stages import SeriesOut

SECONDS_PER_DAY = 86_400.0


def add_series_values(session: Session, epoch_id: int, t_utc: datetime, values: Sequence[SeriesOut]) -> None:
    """Store each point's displacement with velocity and acceleration by backward differences (per day)."""
    for value in values:
        old = session.scalar(select(SeriesValue).where(SeriesValue.point_id == value.point_id,
                                                       SeriesValue.epoch_id == epoch_id))
        if old is not None:
            session.delete(old)
            session.flush()
        prev = session.scalar(select(SeriesValue).where(SeriesValue.point_id == value.point_id,
                                                        SeriesValue.t_utc < t_utc)
                              .order_by(SeriesValue.t_utc.desc()).limit(1))
        velocity = acceleration = None
        if prev is not None:
            days = (t_utc - prev.t_utc).total_seconds() / SECONDS_PER_DAY
            if days > 0:
                velocity = (value.displacement_m - prev.displacement_m) / days
                if prev.velocity_m_per_day is not None:
                    acceleration = (velocity - prev.velocity_m_per_day) / days
        session.add(SeriesValue(point_id=value.point_id, zone=value.zone, epoch_id=epoch_id, t_utc=t_utc,
                                dx_m=value.dx_m, dy_m=value.dy_m, dz_m=value.dz_m,
                                displacement_m=value.displacement_m, velocity_m_per_day=velocity,
                                acceleration_m_per_day2=acceleration))
