"""Hand due jobs to the configured executor: run them here (local) or publish one message per claimable job."""

from __future__ import annotations

import importlib
from datetime import datetime
from typing import Any

from sqlalchemy import func, or_, select

from server.context import ServerContext, now_utc
from server.db.models import Job
from server.db.session import transaction
from server.processing.queue import release_dead_workers
from shared.log import get_logger

log = get_logger("server.dispatch")

_APPS: dict[str, Any] = {}


def claimable(session: Any, now: datetime) -> int:
    """Jobs a worker could claim now: due queued ones and running ones whose lease ran out."""
    return int(session.scalar(select(func.count()).select_from(Job).where(or_(
        (Job.state == "queued") & (Job.next_run_at <= now),
        (Job.state == "running") & (Job.lease_until < now)))) or 0)


def celery_app(ctx: ServerContext) -> Any:
    """The Celery app of this server configuration (one per broker URL and process)."""
    from server.processing.celery_app import make_app
    url = str(ctx.config.processing.broker_url)
    if url not in _APPS:
        _APPS[url] = make_app(ctx.config)
    return _APPS[url]


def waiting_messages(app: Any, queue: str) -> int:
    """Messages in the job queue not yet delivered to a worker (declaring the queue if it is new)."""
    with app.connection_for_write() as conn:
        declared = conn.default_channel.queue_declare(queue=queue, durable=True, auto_delete=False)
        return int(declared.message_count)


def dispatch(ctx: ServerContext) -> int:
    """executor = 'celery': publish as many messages as claimable jobs lack one; how many were published.

    Jobs of dead workers (silent heartbeat) become claimable first. Extra messages are harmless (a worker
    finding nothing to claim ends the task); a job without a message gets one on the next call, so `serve`
    and `reprocess` call this every poll.
    """
    from server.processing.celery_app import TASK
    with transaction(ctx.sessions) as session:
        now = now_utc()
        for job_id in release_dead_workers(session, now, ctx.config.processing.worker_timeout_s):
            log.warning("dead_worker_lease_released", job=job_id)
        due = claimable(session, now)
    if due == 0:
        return 0
    app = celery_app(ctx)
    missing = due - waiting_messages(app, ctx.config.processing.broker_queue)
    if missing <= 0:
        return 0
    with app.producer_or_acquire() as producer:
        for _ in range(missing):
            app.send_task(TASK, producer=producer)
    log.info("jobs_dispatched", messages=missing, claimable=due)
    return missing


def run_due(ctx: ServerContext) -> Any:
    """The processing step of a server round: run due jobs in this process (local) or dispatch them (celery)."""
    if ctx.config.processing.executor == "celery":
        return {"dispatched": dispatch(ctx)}
    from server.processing.worker import process_available
    return process_available(ctx)


def broker_reachable(url: str, timeout_s: float = 3.0) -> bool:
    """True when the broker at url accepts a connection (for checks and tests)."""
    try:
        with _connection(url, connect_timeout=timeout_s) as conn:
            conn.ensure_connection(max_retries=1)
        return True
    except Exception:
        return False


def delete_queue(url: str, queue: str) -> None:
    """Remove a queue and its messages from the broker (a test's or a benchmark's own queue)."""
    with _connection(url, connect_timeout=3.0) as conn:
        conn.default_channel.queue_delete(queue=queue)


def _connection(url: str, connect_timeout: float) -> Any:
    """A kombu connection to the broker (kombu is untyped: Any)."""
    kombu: Any = importlib.import_module("kombu")
    return kombu.Connection(url, connect_timeout=connect_timeout)
