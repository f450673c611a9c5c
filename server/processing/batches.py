"""Reprocessing batches: queue the archive epochs of a time range behind live epochs; progress from DB counts."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from datetime import UTC, date, datetime, time, timedelta
from typing import Any

from sqlalchemy import func, select

from server.context import ServerContext, now_utc
from server.db.models import Batch, Epoch, Job, SeriesValue
from server.db.session import transaction
from server.processing.queue import ARCHIVE_PRIORITY, enqueue
from shared.errors import SlopewatchError
from shared.log import get_logger

log = get_logger("server.batches")


def parse_when(text: str, option: str, *, end_of_day: bool = False) -> datetime:
    """A DATE (YYYY-MM-DD: its start, or with end_of_day the next day's) or an ISO time (UTC if no zone)."""
    try:
        if len(text) == 10:
            day = date.fromisoformat(text)
            start = datetime.combine(day, time(), tzinfo=UTC)
            return start + timedelta(days=1) if end_of_day else start
        when = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise SlopewatchError(f"{option} {text!r}: expected a date YYYY-MM-DD or a time "
                              "YYYY-MM-DDTHH:MM:SSZ") from None
    return when.replace(tzinfo=UTC) if when.tzinfo is None else when.astimezone(UTC)


def rerun_stages(configured: list[str], named: list[str] | None) -> list[str]:
    """The stages a batch re-runs: all, or the named ones and every configured stage after the first of them
    (a stage's products feed the later stages)."""
    if not named:
        return list(configured)
    unknown = [s for s in named if s not in configured]
    if unknown:
        raise SlopewatchError(f"--stages {' '.join(unknown)}: not among processing.stages {configured}")
    first = min(configured.index(s) for s in named)
    return configured[first:]


@dataclass(frozen=True)
class Queued:
    """What create_batch queued."""

    batch_id: int
    total: int
    stages: list[str]
    skipped_busy: int
    skipped_reference: int


def create_batch(ctx: ServerContext, start: datetime, end: datetime, stages: list[str] | None = None,
                 priority: str = "normal") -> Queued:
    """Queue every processable epoch with start <= t < end (not the reference, not one already queued)."""
    if end <= start:
        raise SlopewatchError(f"--to ({end.isoformat()}) must be after --from ({start.isoformat()})")
    if priority not in ARCHIVE_PRIORITY:
        raise SlopewatchError(f"--priority {priority!r}: expected one of {sorted(ARCHIVE_PRIORITY)}")
    cfg = ctx.config.processing
    rerun = rerun_stages(cfg.stages, stages)
    now = now_utc()
    with transaction(ctx.sessions) as session:
        query = select(Epoch).where(Epoch.t_utc >= start, Epoch.t_utc < end).order_by(Epoch.t_utc)
        if not cfg.process_incomplete:
            query = query.where(Epoch.complete.is_(True))
        epochs = session.scalars(query).all()
        busy = {j.epoch_id for j in session.scalars(select(Job).where(Job.state.in_(("queued", "running"))))}
        chosen = [e for e in epochs if not e.is_reference and e.id not in busy]
        if not chosen:
            raise SlopewatchError(f"no epoch to reprocess between {start.isoformat()} and {end.isoformat()} "
                                  f"({len(epochs)} in the range: {len(busy & {e.id for e in epochs})} already "
                                  f"queued or running, {sum(e.is_reference for e in epochs)} the reference)")
        batch = Batch(created_at=now, from_utc=start, to_utc=end, stages=rerun, priority=priority,
                      total=len(chosen), state="running")
        session.add(batch)
        session.flush()
        for epoch in chosen:
            enqueue(session, epoch, now, fresh=True, rerun=rerun, priority=ARCHIVE_PRIORITY[priority],
                    batch_id=batch.id)
        queued = Queued(batch.id, len(chosen), rerun, sum(1 for e in epochs if e.id in busy),
                        sum(1 for e in epochs if e.is_reference))
    log.info("batch_queued", **asdict(queued))
    return queued


@dataclass(frozen=True)
class Progress:
    """A batch's progress, counted in the database."""

    batch_id: int
    total: int
    done: int
    rejected: int
    failed: int
    left: int
    epochs_per_min: float | None
    time_left_s: float | None
    finished: bool
    summary: str | None

    @property
    def finished_epochs(self) -> int:
        """Epochs with their final outcome for this batch."""
        return self.done + self.rejected + self.failed

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {**asdict(self), "finished_epochs": self.finished_epochs}

    def line(self, width: int = 30) -> str:
        """One progress line: bar, counts, rate, time left."""
        filled = round(width * self.finished_epochs / self.total) if self.total else width
        rate = "-" if self.epochs_per_min is None else f"{self.epochs_per_min:.1f}"
        left = "-" if self.time_left_s is None else _duration(self.time_left_s)
        return (f"batch {self.batch_id} [{'#' * filled}{'.' * (width - filled)}] {self.finished_epochs}/{self.total}"
                f"  done {self.done}  rejected {self.rejected}  failed {self.failed}  left {self.left}"
                f"  {rate} epochs/min  {left} left")


def _duration(seconds: float) -> str:
    s = round(seconds)
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def progress(ctx: ServerContext, batch_id: int) -> Progress:
    """Count the batch's jobs by outcome; the first call that finds none left closes it with its summary."""
    with transaction(ctx.sessions) as session:
        batch = session.get(Batch, batch_id)
        if batch is None:
            raise SlopewatchError(f"batch {batch_id} does not exist")
        rows = session.execute(select(Job.state, Epoch.state, func.count()).join(Epoch, Epoch.id == Job.epoch_id)
                               .where(Job.batch_id == batch_id).group_by(Job.state, Epoch.state)).all()
        counts = {"done": 0, "rejected": 0, "failed": 0, "left": 0}
        for job_state, epoch_state, n in rows:
            if job_state == "done":
                counts["rejected" if epoch_state == "rejected" else "done"] += n
            elif job_state == "failed":
                counts["failed"] += n
            else:
                counts["left"] += n
        finished = counts["done"] + counts["rejected"] + counts["failed"]
        counts["left"] = max(batch.total - finished, 0)
        now = now_utc()
        minutes = max((now - batch.created_at).total_seconds() / 60.0, 1e-9)
        rate = finished / minutes if finished else None
        time_left = counts["left"] / rate * 60.0 if rate else None
        if counts["left"] == 0 and batch.state != "finished":
            batch.state, batch.finished_at = "finished", now
            batch.summary = _summary(session, batch, counts)
            log.info("batch_finished", batch=batch_id, summary=batch.summary)
        return Progress(batch_id, batch.total, counts["done"], counts["rejected"], counts["failed"], counts["left"],
                        rate, time_left, batch.state == "finished", batch.summary)


def _summary(session: Any, batch: Batch, counts: dict[str, int]) -> str:
    """The one line a batch says instead of alert mail: outcomes and the largest displacement it measured."""
    top = session.execute(select(SeriesValue.point_id, SeriesValue.displacement_m, SeriesValue.t_utc)
                          .join(Job, Job.epoch_id == SeriesValue.epoch_id).where(Job.batch_id == batch.id)
                          .order_by(func.abs(SeriesValue.displacement_m).desc()).limit(1)).first()
    largest = "no series values" if top is None else \
        f"largest displacement {top[1]:.3f} m at {top[0]} ({top[2]:%Y-%m-%d %H:%M} UTC)"
    return (f"batch {batch.id}: {counts['done']} historical epochs reprocessed "
            f"({batch.from_utc:%Y-%m-%d} to {batch.to_utc:%Y-%m-%d}), {counts['rejected']} rejected, "
            f"{counts['failed']} failed; series updated, no alert mail sent; {largest}")
