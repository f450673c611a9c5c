"""executor = "celery": the Celery application, its one task, and the settings a reliable queue needs.

A message means "a job is due": the task claims the next due job in the database (live epochs before archive
batches) and runs it with the same functions as a local worker (run_job). The database stays the ledger:
a duplicate or stale message finds nothing to claim and ends; the lease fence refuses a late commit.
Messages are published by dispatch() (server/processing/dispatch.py) for the jobs that are claimable.

Settings (PLATFORM-NOTES, Celery): late acknowledgement and reject on worker loss (a killed worker's message
is redelivered), prefetch 1 and one process per worker (`-c 1`: one job per process, none held back), time
limits from stage_timeout_s (each stage is limited inside run_job; the task as a whole by all its stages).
"""

from __future__ import annotations

import os
from typing import Any

from celery import Celery
from celery.signals import worker_process_init, worker_process_shutdown

from shared.config.server import ServerConfig

TASK = "slopewatch.process_next"
CONFIG_ENV = "SLOPEWATCH_SERVER_CONFIG"

_STATE: dict[str, Any] = {}


def task_time_limits_s(config: ServerConfig) -> tuple[float, float]:
    """(soft, hard) time limit of one task: every stage at its stage_timeout_s, plus commit slack."""
    soft = config.processing.stage_timeout_s * max(len(config.processing.stages), 1) + 60.0
    return soft, soft + 60.0


def make_app(config: ServerConfig) -> Celery:
    """The Celery app for a server configuration (executor = 'celery')."""
    if config.processing.broker_url is None:
        raise ValueError("executor = 'celery' needs processing.broker_url")
    soft, hard = task_time_limits_s(config)
    app = Celery("slopewatch", broker=config.processing.broker_url, set_as_current=False)
    app.conf.update(
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        worker_concurrency=1,
        task_soft_time_limit=soft,
        task_time_limit=hard,
        task_ignore_result=True,
        task_default_queue=config.processing.broker_queue,
        task_create_missing_queues=True,
        task_serializer="json",
        accept_content=["json"],
        broker_connection_retry_on_startup=True,
        worker_hijack_root_logger=False,
        worker_send_task_events=False,
        worker_max_tasks_per_child=None,
    )
    app.task(name=TASK, bind=True, acks_late=True, reject_on_worker_lost=True)(_process_next)
    return app


def _process_next(task: Any) -> str:
    """The task: claim the next due job and run it; 'idle' when the database has none claimable."""
    from server.processing.worker import claim_next, run_job
    ctx, name = _worker_context()
    job = claim_next(ctx, name)
    if job is None:
        return "idle"
    return run_job(ctx, job, name)


def _worker_context() -> tuple[Any, str]:
    """This worker process's server context and name (opened once per pool process)."""
    if "ctx" not in _STATE:
        from server.context import ServerContext
        from server.processing.heartbeats import register_worker, worker_name
        from server.processing.stages import preload_stages
        ctx = ServerContext.open(os.environ[CONFIG_ENV])
        preload_stages(ctx.config)  # the stages' modules (numpy, OpenCV, the pipeline): once per pool process
        name = worker_name()
        register_worker(ctx, name, "celery")
        _STATE.update(ctx=ctx, name=name)
    return _STATE["ctx"], _STATE["name"]


def _on_process_init(**_: Any) -> None:
    """A pool process starts: open its own database connections and record its heartbeat row."""
    _STATE.clear()
    if CONFIG_ENV in os.environ:
        _worker_context()


def _on_process_shutdown(**_: Any) -> None:
    """A pool process ends cleanly: mark it stopped so that a job it held is retaken at once."""
    if "ctx" in _STATE:
        from server.processing.heartbeats import worker_stopped
        try:
            worker_stopped(_STATE["ctx"], _STATE["name"])
        finally:
            _STATE["ctx"].close()
            _STATE.clear()


worker_process_init.connect(_on_process_init, weak=False)
worker_process_shutdown.connect(_on_process_shutdown, weak=False)


def worker_argv(config: ServerConfig, hostname: str) -> list[str]:
    """The `celery worker` arguments of one slopewatch worker: one process, prefetch 1, our queue."""
    return ["worker", "--concurrency", "1", "--pool", "prefork", "--prefetch-multiplier", "1",
            "--hostname", f"slopewatch@{hostname}", "--queues", config.processing.broker_queue,
            "--loglevel", config.log_level.upper(),
            "--without-gossip", "--without-mingle"]
