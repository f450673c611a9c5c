"""The durable job queue in the database: enqueue, claim with a lease token, fence commits, retry with backoff.

The database is the ledger whatever runs the jobs (local processes or Celery workers): a claim gives the job
a fresh lease token; every commit of a result first checks, under a row lock, that the job still holds that
token and an unexpired lease (holds_lease), so a worker that lost its lease (paused, partitioned, or its job
retaken after a missed heartbeat) never overwrites a newer result.
"""

from __future__ import annotations

import uuid
from collections.abc import Sequence
from datetime import datetime, timedelta

from sqlalchemy import or_, select, update
from sqlalchemy.orm import Session

from server.db.models import Epoch, Job, StageRun, Worker


class LeaseLost(Exception):
    """The job's lease token changed or its lease ran out: this attempt may not commit."""


LIVE_PRIORITY = 0
ARCHIVE_PRIORITY = {"normal": 10, "low": 20}


def enqueue(session: Session, epoch: Epoch, now: datetime, *, fresh: bool = False,
            rerun: Sequence[str] | None = None, priority: int = LIVE_PRIORITY, batch_id: int | None = None) -> Job:
    """Queue an epoch for processing (again, when it has a job).

    fresh reruns even the stages already done (rerun: only those); live epochs (priority 0, no batch) are
    claimed before any archive batch's.
    """
    if fresh:
        done = (StageRun.epoch_id == epoch.id) & (StageRun.status == "done")
        if rerun is not None:
            done = done & StageRun.stage.in_(list(rerun))
        session.execute(update(StageRun).where(done).values(status="superseded"))
    job = session.scalar(select(Job).where(Job.epoch_id == epoch.id))
    if job is None:
        job = Job(epoch_id=epoch.id, state="queued", attempts=0, next_run_at=now, created_at=now, updated_at=now)
        session.add(job)
    else:
        job.state, job.next_run_at, job.updated_at, job.attempts, job.last_error = "queued", now, now, 0, None
        job.lease_until, job.lease_token = None, None
    job.priority, job.batch_id = priority, batch_id
    epoch.state = "queued"
    return job


def claim(session: Session, worker: str, now: datetime, lease_s: float) -> Job | None:
    """Take the most urgent due job (live before archive, then oldest), or a running one whose lease ran out
    (its worker died), with a new lease token."""
    candidates = session.scalars(
        select(Job.id).where(or_(
            (Job.state == "queued") & (Job.next_run_at <= now),
            (Job.state == "running") & (Job.lease_until < now),
        )).order_by(Job.priority, Job.next_run_at, Job.id).limit(5)
    ).all()
    for job_id in candidates:
        taken = session.execute(
            update(Job).where(Job.id == job_id, or_(
                (Job.state == "queued") & (Job.next_run_at <= now),
                (Job.state == "running") & (Job.lease_until < now),
            )).values(state="running", worker=worker, lease_until=now + timedelta(seconds=lease_s),
                      lease_token=uuid.uuid4().hex, attempts=Job.attempts + 1, updated_at=now)
        )
        if taken.rowcount == 1:  # type: ignore[attr-defined]
            job = session.get(Job, job_id, populate_existing=True)
            if job is not None:
                return job
    return None


def heartbeat(session: Session, job_id: int, token: str, now: datetime, lease_s: float) -> bool:
    """Extend a job's lease while its token is current; False when the lease was lost."""
    result = session.execute(update(Job).where(Job.id == job_id, Job.lease_token == token, Job.state == "running",
                                               Job.lease_until >= now)
                             .values(lease_until=now + timedelta(seconds=lease_s), updated_at=now))
    return bool(result.rowcount == 1)  # type: ignore[attr-defined]


def holds_lease(session: Session, job_id: int, token: str, now: datetime) -> bool:
    """Lock the job's row and say whether this token still holds an unexpired lease (the commit fence)."""
    row = session.scalar(select(Job).where(Job.id == job_id).with_for_update())
    return (row is not None and row.state == "running" and row.lease_token == token
            and row.lease_until is not None and row.lease_until >= now)


def fence(session: Session, job_id: int, token: str, now: datetime) -> None:
    """Raise LeaseLost unless this token holds the job's lease (call first in every result transaction)."""
    if not holds_lease(session, job_id, token, now):
        raise LeaseLost(f"job {job_id}: lease token {token[:8]} no longer holds the lease")


def retry_delay_s(attempts: int, backoff_s: float) -> float:
    """Exponential backoff: backoff_s, 2x, 4x, ... (capped at 64x)."""
    return float(backoff_s * 2 ** min(max(attempts - 1, 0), 6))


def fail(session: Session, job: Job, error: str, now: datetime, max_attempts: int, backoff_s: float) -> str:
    """Record a failed attempt: requeue with backoff, or give up; returns the new state."""
    job.last_error = error[-4000:]
    job.updated_at = now
    job.lease_until, job.lease_token = None, None
    if job.attempts >= max_attempts:
        job.state = "failed"
    else:
        job.state = "queued"
        job.next_run_at = now + timedelta(seconds=retry_delay_s(job.attempts, backoff_s))
    return job.state


def release_dead_workers(session: Session, now: datetime, timeout_s: float) -> list[int]:
    """End the lease of running jobs whose worker stopped, never beat, or beat last more than timeout_s ago.

    Works across hosts (the heartbeats are in the database): after kill -9 or a pause the epoch is retaken
    after timeout_s instead of lease_s; the old holder's later commit is refused by the fence.
    """
    released = []
    silent_since = now - timedelta(seconds=timeout_s)
    for job in session.scalars(select(Job).where(Job.state == "running", Job.lease_until >= now)).all():
        worker = session.get(Worker, job.worker) if job.worker else None
        if worker is None or worker.stopped_at is not None or worker.seen_at < silent_since:
            job.lease_until = now - timedelta(microseconds=1)
            released.append(job.id)
    return released
