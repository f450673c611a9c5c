"""The status that /health and the web pages' status strip show, and the cache that rebuilds it once a second.

One background build (single flight, stale-while-revalidate) reads the database; every request in between
gets the snapshot in memory, so a flood of probes or of open browser tabs costs the database nothing more.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from typing import Generic, TypeVar

from sqlalchemy import func, select
from starlette.concurrency import run_in_threadpool

from server.alerts.decision import RANK
from server.context import ServerContext, now_utc
from server.db.models import Alert, Capture, Epoch, Job, Station, Telemetry

T = TypeVar("T")
STATUS_TTL_S = 1.0
STATUS_MAX_AGE_S = 3.0  # a dead database shows within this


@dataclass(frozen=True)
class StationStatus:
    """A station's newest upload and telemetry, and whether each is older than its limit."""

    station_id: str
    last_upload_at: datetime | None
    last_capture_at: datetime | None
    last_telemetry_at: datetime | None
    upload_stale: bool
    telemetry_stale: bool


@dataclass(frozen=True)
class Status:
    """What the status strip shows: alert level, newest measured epoch, stations, queue, stale warnings."""

    at: datetime
    level: str | None
    active_alerts: int
    newest_epoch_id: int | None
    newest_epoch_at: datetime | None
    epoch_stale: bool
    stations: tuple[StationStatus, ...]
    queue_backlog: int
    backlog_warning: bool
    warnings: tuple[str, ...]

    @property
    def stale(self) -> bool:
        """Whether any figure is older than its limit (or the queue is backed up)."""
        return bool(self.warnings)


def _age_h(now: datetime, t: datetime | None) -> float:
    return float("inf") if t is None else (now - t).total_seconds() / 3600.0


def read_status(ctx: ServerContext, now: datetime | None = None) -> Status:
    """The status now, from the database."""
    now = now or now_utc()
    web = ctx.config.web
    with ctx.sessions() as session:
        levels = [lv for lv in session.scalars(select(Alert.level).where(Alert.active.is_(True))).all()]
        newest = session.execute(select(Epoch.id, Epoch.t_utc).where(Epoch.state == "done")
                                 .order_by(Epoch.t_utc.desc()).limit(1)).first()
        backlog = int(session.scalar(select(func.count()).select_from(Job)
                                     .where(Job.state.in_(("queued", "running")))) or 0)
        uploads = dict(session.execute(select(Capture.station_id, func.max(Capture.received_at_utc))
                                       .group_by(Capture.station_id)).all())
        tele = dict(session.execute(select(Telemetry.station_id, func.max(Telemetry.t_utc))
                                    .group_by(Telemetry.station_id)).all())
        rows = session.execute(select(Station.id, Station.last_capture_at, Station.last_telemetry_at)
                               .order_by(Station.id)).all()
    stations = []
    warnings: list[str] = []
    for station_id, last_capture, last_tele in rows:
        # a picture captured at t arrived at or after t: the station row's newest capture bounds the upload time
        upload = max((t for t in (uploads.get(station_id), last_capture) if t is not None), default=None)
        telemetry = max((t for t in (last_tele, tele.get(station_id)) if t is not None), default=None)
        up_stale = _age_h(now, upload) > web.stale_upload_h
        tele_stale = _age_h(now, telemetry) > web.stale_telemetry_h
        if up_stale:
            warnings.append(f"no upload from {station_id} for more than {web.stale_upload_h:g} h")
        if tele_stale:
            warnings.append(f"no telemetry from {station_id} for more than {web.stale_telemetry_h:g} h")
        stations.append(StationStatus(station_id, upload, last_capture, telemetry, up_stale, tele_stale))
    epoch_at = newest[1] if newest else None
    epoch_stale = _age_h(now, epoch_at) > web.stale_epoch_h
    if epoch_stale:
        warnings.append(f"no measured epoch for more than {web.stale_epoch_h:g} h")
    backlog_warning = backlog > web.queue_backlog_max
    if backlog_warning:
        warnings.append(f"{backlog} epochs wait for processing (limit {web.queue_backlog_max})")
    known = [lv for lv in levels if lv in RANK]
    level = max(known, key=RANK.__getitem__) if known else None
    return Status(at=now, level=level, active_alerts=len(levels), newest_epoch_id=newest[0] if newest else None,
                  newest_epoch_at=epoch_at, epoch_stale=epoch_stale, stations=tuple(stations),
                  queue_backlog=backlog, backlog_warning=backlog_warning, warnings=tuple(warnings))


@dataclass(frozen=True)
class StatusSnapshot:
    """The /health document (bytes, as served)."""

    health: bytes


class SnapshotCache(Generic[T]):
    """Single-flight, stale-while-revalidate cache of one value built by a blocking function."""

    def __init__(self, build: Callable[[], T], ttl_s: float = STATUS_TTL_S,
                 max_age_s: float = STATUS_MAX_AGE_S) -> None:
        self.build = build
        self.ttl_s = ttl_s
        self.max_age_s = max_age_s
        self._value: tuple[float, T] | None = None
        self._task: asyncio.Task[T] | None = None

    async def _refresh(self) -> T:
        value = await run_in_threadpool(self.build)
        self._value = (time.monotonic(), value)
        return value

    def _start(self) -> asyncio.Task[T]:
        if self._task is None or self._task.done():
            self._task = asyncio.ensure_future(self._refresh())
            self._task.add_done_callback(lambda t: t.cancelled() or t.exception())
        return self._task

    def peek(self) -> T | None:
        """The value if usable without waiting (starting a rebuild once it is older than the TTL)."""
        hit = self._value
        if hit is None:
            return None
        age = time.monotonic() - hit[0]
        if age > self.ttl_s:
            self._start()
        return hit[1] if age <= self.max_age_s else None

    async def get(self) -> T:
        """A usable value, waiting for a build when there is none."""
        hit = self.peek()
        if hit is not None:
            return hit
        return await asyncio.shield(self._start())

    def invalidate(self) -> None:
        """Forget the value: the next reader waits for a fresh build (after a change made by a request)."""
        self._value = None


def status_cache(ctx: ServerContext, health_body: Callable[[ServerContext], bytes]) -> SnapshotCache[StatusSnapshot]:
    """The shared cache of /health, for one app (the pages' status strip is built with their fragments)."""
    return SnapshotCache(lambda: StatusSnapshot(health=health_body(ctx)))
