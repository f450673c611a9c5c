"""The durable job queue in the database: enqueue, claim with a lease, finish, retry with backoff."""

from __future__ import annotations

import os
from datetime import datetime, timedelta

from sqlalchemy import or_, select, update
from sqlalchemy.orm import Session

from server.db.models import Epoch, Job, StageRun


def enqueue(session: Session, epoch: Epoch, now: datetime, *, fresh: bool = False) -> Job:
    """Queue an epoch for processing (again, when it has a job); fresh reruns even the stages already done."""
    if fresh:
        session.execute(update(StageRun).where(StageRun.epoch_id == epoch.id, StageRun.status == "done")
                        .values(status="superseded"))
    job = session.scalar(select(Job).where(Job.epoch_id == epoch.id))
    if job is None:
        job = Job(epoch_id=epoch.id, state="queued", attempts=0, next_run_at=now, created_at=now, updated_at=now)
        session.add(job)
    else:
        job.state, job.next_run_at, job.updated_at, job.attempts, job.last_error = "queued", now, now, 0, None
        job.lease_until = None
    epoch.state = "queued"
    return job


def claim(session: Session, worker: str, now: datetime, lease_s: float) -> Job | None:
    """Take the oldest due job, or a running one whose lease ran out (its worker died); None when idle."""
    candidates = session.scalars(
        select(Job.id).where(or_(
            (Job.state == "queued") & (Job.next_run_at <= now),
            (Job.state == "running") & (Job.lease_until < now),
        )).order_by(Job.next_run_at, Job.id).limit(5)
    ).all()
    for job_id in candidates:
        taken = session.execute(
            update(Job).where(Job.id == job_id, or_(
                (Job.state == "queued") & (Job.next_run_at <= now),
                (Job.state == "running") & (Job.lease_until < now),
            )).values(state="running", worker=worker, lease_until=now + timedelta(seconds=lease_s),
                      attempts=Job.attempts + 1, updated_at=now)
        )
        if taken.rowcount == 1:  # type: ignore[attr-defined]
            job = session.get(Job, job_id, populate_existing=True)
            if job is not None:
                return job
    return None


def heartbeat(session: Session, job_id: int, worker: str, now: datetime, lease_s: float) -> bool:
    """Extend a job's lease; False when another worker took it over."""
    result = session.execute(update(Job).where(Job.id == job_id, Job.worker == worker, Job.state == "running")
                             .values(lease_until=now + timedelta(seconds=lease_s), updated_at=now))
    return bool(result.rowcount == 1)  # type: ignore[attr-defined]


def retry_delay_s(attempts: int, backoff_s: float) -> float:
    """Exponential backoff: backoff_s, 2x, 4x, ... (capped at 64x)."""
    return float(backoff_s * 2 ** min(max(attempts - 1, 0), 6))


def fail(session: Session, job: Job, error: str, now: datetime, max_attempts: int, backoff_s: float) -> str:
    """Record a failed attempt: requeue with backoff, or give up; returns the new state."""
    job.last_error = error[-4000:]
    job.updated_at = now
    job.lease_until = None
    if job.attempts >= max_attempts:
        job.state = "failed"
    else:
        job.state = "queued"
        job.next_run_at = now + timedelta(seconds=retry_delay_s(job.attempts, backoff_s))
    return job.state


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # a process of another user holds that pid
    return True


def release_dead_local(session: Session, host: str, now: datetime) -> list[int]:
    """End the lease of running jobs whose worker (host:pid) was on this host and is dead; their ids.

    After kill -9 and a restart the epoch resumes at once instead of after lease_s; a worker on another
    host, or a live pid, keeps its lease.
    """
    released = []
    for job in session.scalars(select(Job).where(Job.state == "running", Job.lease_until >= now)).all():
        worker_host, _, pid = (job.worker or "").rpartition(":")
        if worker_host == host and pid.isdigit() and not _pid_alive(int(pid)):
            job.lease_until = now - timedelta(microseconds=1)
            released.append(job.id)
    return released
