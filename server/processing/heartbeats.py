"""Worker identity and heartbeats: the workers table, and the thread that keeps a running job's lease."""

from __future__ import annotations

import os
import socket
import threading
from datetime import datetime

from sqlalchemy import update
from sqlalchemy.orm import Session

from server.context import ServerContext, now_utc
from server.db.models import Worker
from server.db.session import transaction
from server.processing.queue import heartbeat
from shared.log import get_logger

log = get_logger("server.worker")

HOST_ENV = "SLOPEWATCH_WORKER_HOST"


def worker_host() -> str:
    """This worker's host name: $SLOPEWATCH_WORKER_HOST (e.g. a Celery node name) or the machine's."""
    return os.environ.get(HOST_ENV) or socket.gethostname()


def worker_name() -> str:
    """host:pid of this process."""
    return f"{worker_host()}:{os.getpid()}"


def register_worker(ctx: ServerContext, name: str, executor: str) -> None:
    """Record (or revive) this worker's row with a fresh heartbeat."""
    with transaction(ctx.sessions) as session:
        alive(session, name, now_utc(), executor)


def alive(session: Session, name: str, now: datetime, executor: str | None = None) -> None:
    """Renew (or create) this worker's row in a transaction, e.g. the one that claims a job for it."""
    row = session.get(Worker, name)
    if row is None:
        host, _, pid = name.rpartition(":")
        session.add(Worker(name=name, host=host[:64], pid=int(pid) if pid.isdigit() else 0,
                           executor=executor or "local", started_at=now, seen_at=now))
        session.flush()
        return
    if row.stopped_at is not None:
        row.started_at = now
    row.seen_at, row.stopped_at = now, None
    if executor is not None:
        row.executor = executor


def beat(ctx: ServerContext, name: str, now: datetime | None = None) -> None:
    """Renew this worker's heartbeat."""
    with transaction(ctx.sessions) as session:
        session.execute(update(Worker).where(Worker.name == name).values(seen_at=now or now_utc()))


def worker_stopped(ctx: ServerContext, name: str) -> None:
    """Mark this worker stopped (a clean exit): its running job, if any, is retaken at once."""
    with transaction(ctx.sessions) as session:
        session.execute(update(Worker).where(Worker.name == name).values(stopped_at=now_utc()))


class JobHeartbeat:
    """While a job runs: every heartbeat_s renew its lease (with its token) and the worker's heartbeat.

    `lost` is set once the lease cannot be renewed (taken over, or expired while the process was paused);
    the job then stops at its next stage boundary, and any commit it tries is refused by the fence anyway.
    """

    def __init__(self, ctx: ServerContext, job_id: int, token: str, worker: str) -> None:
        self.ctx, self.job_id, self.token, self.worker = ctx, job_id, token, worker
        self.lost = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"heartbeat-job-{job_id}", daemon=True)

    def __enter__(self) -> JobHeartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=30)

    def _run(self) -> None:
        cfg = self.ctx.config.processing
        while not self._stop.wait(cfg.heartbeat_s):
            try:
                now = now_utc()
                with transaction(self.ctx.sessions) as session:
                    renewed = heartbeat(session, self.job_id, self.token, now, cfg.lease_s)
                    session.execute(update(Worker).where(Worker.name == self.worker).values(seen_at=now))
            except Exception as exc:  # a database hiccup: try again next beat, the lease has slack
                log.warning("heartbeat_failed", job=self.job_id, error=str(exc)[:300])
                continue
            if not renewed:
                log.warning("lease_lost", job=self.job_id, token=self.token[:8])
                self.lost.set()
                return
