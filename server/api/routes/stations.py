"""Stations, their telemetry, and virtual-point series."""

from __future__ import annotations

import csv
import io
from datetime import datetime
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import Response
from sqlalchemy import func, select

from server.api.deps import IdPath, ReadDep, SessionDep, TimeQuery
from server.api.routes.epochs import _point
from server.api.schemas import ErrorResponse, PointValue, SeriesOut, StationOut, TelemetryOut, TelemetryPage
from server.db.models import Capture, SeriesValue, Station, Telemetry

router = APIRouter(prefix="/api/v1", tags=["stations"],
                   responses={401: {"model": ErrorResponse}, 404: {"model": ErrorResponse}})


def _telemetry(t: Telemetry) -> TelemetryOut:
    return TelemetryOut(t_utc=t.t_utc, source=t.source, battery_v=t.battery_v,
                        box_temperature_c=t.box_temperature_c, camera_temperature_c=t.camera_temperature_c,
                        humidity_pct=t.humidity_pct, signal_csq=t.signal_csq, clock_offset_s=t.clock_offset_s)


@router.get("/stations", response_model=list[StationOut])
def list_stations(session: SessionDep, _: ReadDep) -> list[StationOut]:
    """Every station with its latest readings."""
    out = []
    for s in session.scalars(select(Station).order_by(Station.id)).all():
        n = int(session.scalar(select(func.count()).select_from(Capture).where(Capture.station_id == s.id)) or 0)
        t = session.scalar(select(Telemetry).where(Telemetry.station_id == s.id)
                           .order_by(Telemetry.t_utc.desc()).limit(1))
        out.append(StationOut(id=s.id, camera_key=s.camera_key, last_capture_at=s.last_capture_at,
                              last_telemetry_at=t.t_utc if t else s.last_telemetry_at, captures=n,
                              latest=_telemetry(t) if t else None))
    return out


@router.get("/stations/{station_id}/telemetry", response_model=TelemetryPage)
def station_telemetry(station_id: IdPath, session: SessionDep, _: ReadDep,
                      since: TimeQuery = None, until: TimeQuery = None,
                      limit: Annotated[int, Query(ge=1, le=10_000)] = 500) -> TelemetryPage:
    """Sensor readings of a station, newest first, optionally within [since, until]."""
    if session.get(Station, station_id) is None:
        raise HTTPException(404, f"station {station_id!r} does not exist")
    query = select(Telemetry).where(Telemetry.station_id == station_id)
    if since is not None:
        query = query.where(Telemetry.t_utc >= _aware(since, "since"))
    if until is not None:
        query = query.where(Telemetry.t_utc <= _aware(until, "until"))
    rows = session.scalars(query.order_by(Telemetry.t_utc.desc()).limit(limit)).all()
    return TelemetryPage(station_id=station_id, items=[_telemetry(t) for t in rows])


def _aware(value: datetime, name: str) -> datetime:
    if value.tzinfo is None:
        raise HTTPException(422, f"{name}: give a time zone (e.g. 2026-05-01T00:00:00Z)")
    return value


@router.get("/points/{point_id}/series", response_model=SeriesOut,
            responses={200: {"content": {"text/csv": {}}}})
def point_series(point_id: IdPath, session: SessionDep, _: ReadDep, since: TimeQuery = None,
                 until: TimeQuery = None, format: Literal["json", "csv"] = "json",
                 limit: Annotated[int, Query(ge=1, le=100_000)] = 10_000) -> SeriesOut | Response:
    """Displacement, velocity and acceleration of a virtual point in time order (JSON or CSV)."""
    query = select(SeriesValue).where(SeriesValue.point_id == point_id)
    if since is not None:
        query = query.where(SeriesValue.t_utc >= _aware(since, "since"))
    if until is not None:
        query = query.where(SeriesValue.t_utc <= _aware(until, "until"))
    rows = session.scalars(query.order_by(SeriesValue.t_utc).limit(limit)).all()
    if not rows and session.scalar(select(SeriesValue.id).where(SeriesValue.point_id == point_id).limit(1)) is None:
        raise HTTPException(404, f"virtual point {point_id!r} has no values")
    values = [_point(v) for v in rows]
    if format == "csv":
        buf = io.StringIO()
        writer = csv.writer(buf)
        fields = list(PointValue.model_fields)
        writer.writerow(fields)
        for v in values:
            row = v.model_dump(mode="json")
            writer.writerow(["" if row[f] is None else row[f] for f in fields])
        return Response(buf.getvalue(), media_type="text/csv")
    return SeriesOut(point_id=point_id, values=values)
