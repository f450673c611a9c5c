"""Run queued epochs through the configured stages; a crash resumes at the first stage not done."""

from __future__ import annotations

import hashlib
import signal
import threading
import time
import traceback
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from typing import Any

from sqlalchemy import func, select, update

from server.context import ServerContext, now_utc
from server.db.models import Capture, Epoch, Job, Product, SeriesValue, Stabilisation, StageRun
from server.db.session import transaction
from server.epoch.refusals import classify
from server.processing.attempts import discard, in_final, promote, start_attempt
from server.processing.heartbeats import JobHeartbeat, alive, register_worker, worker_name, worker_stopped
from server.processing.queue import LeaseLost, claim, fail, fence, release_dead_workers
from server.processing.stage_types import CaptureInfo, EpochContext, ReferenceInfo, StageResult
from server.processing.stages import load_plugins, preload_stages, resolve_stage
from server.reference import settle_reference
from server.series_store import add_series_values, lock_points
from shared.log import get_logger

log = get_logger("server.worker")

MEDIA_TYPES = {"png": "image/png", "tif": "image/tiff", "tiff": "image/tiff", "json": "application/json",
               "geojson": "application/geo+json", "csv": "text/csv", "ply": "application/octet-stream",
               "las": "application/octet-stream", "txt": "text/plain", "jpg": "image/jpeg", "toml": "application/toml"}


class StageTimeout(Exception):
    """A stage ran longer than stage_timeout_s."""


__all__ = ["StageTimeout", "build_context", "process_available", "product_dir", "run_job", "worker_loop",
           "worker_name"]


def product_dir(ctx: ServerContext, epoch_id: int) -> Path:
    """products/epoch-000123/ under the data dir."""
    return ctx.paths.products / f"epoch-{epoch_id:06d}"


def _captures(ctx: ServerContext, rows: list[Capture]) -> dict[str, CaptureInfo]:
    return {c.camera_key: CaptureInfo(c.capture_id, c.station_id, c.camera_key, ctx.paths.resolve(c.archive_path),
                                      c.captured_at_utc, c.width_px, c.height_px, c.sidecar) for c in rows}


def _done_results(session: Any, epoch_id: int) -> dict[str, dict[str, Any]]:
    runs = session.scalars(select(StageRun).where(StageRun.epoch_id == epoch_id, StageRun.status == "done")
                           .order_by(StageRun.id)).all()
    return {r.stage: dict(r.qc or {}) for r in runs}


def build_context(ctx: ServerContext, epoch_id: int, attempt: int, workdir: Path | None = None) -> EpochContext:
    """Load what the stages of one epoch may read; they write into workdir (the attempt folder) if given."""
    with ctx.sessions() as session:
        epoch = session.get(Epoch, epoch_id)
        if epoch is None:
            raise LookupError(f"epoch {epoch_id} does not exist")
        caps = session.scalars(select(Capture).where(Capture.epoch_id == epoch_id)).all()
        ref_row = session.scalar(select(Epoch).where(Epoch.is_reference.is_(True)))
        reference = None
        if ref_row is not None:
            ref_caps = session.scalars(select(Capture).where(Capture.epoch_id == ref_row.id)).all()
            reference = ReferenceInfo(ref_row.id, _captures(ctx, list(ref_caps)), product_dir(ctx, ref_row.id),
                                      _done_results(session, ref_row.id))
        return EpochContext(epoch_id=epoch.id, t_utc=epoch.t_utc, complete=epoch.complete,
                            captures=_captures(ctx, list(caps)), site=ctx.site, config=ctx.config,
                            product_dir=workdir or product_dir(ctx, epoch_id),
                            results=_done_results(session, epoch_id),
                            reference=reference, attempt=attempt)


@contextmanager
def _time_limit(seconds: float) -> Iterator[None]:
    """Raise StageTimeout after seconds (only in a process's main thread, where SIGALRM can be used)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def _expired(_sig: int, _frame: Any) -> None:
        raise StageTimeout(f"stage ran longer than {seconds:g} s")

    previous = signal.signal(signal.SIGALRM, _expired)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _check_products(epoch: EpochContext, stage: str, result: StageResult) -> None:
    root = epoch.product_dir.resolve()
    for product in result.products:
        path = product.path.resolve()
        if not path.is_relative_to(root) or not path.is_file():
            raise ValueError(f"stage {stage!r} reported product {product.path} outside {root} or missing")


def _store_result(ctx: ServerContext, session: Any, epoch: EpochContext, run: StageRun, stage: str,
                  result: StageResult, now: datetime) -> None:
    """Record a stage's products (already promoted into the epoch's folder), rotations and series values."""
    final = product_dir(ctx, epoch.epoch_id)
    for product in result.products:
        path = in_final(product.path, epoch.product_dir, final)
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        ext = path.suffix.lstrip(".").lower()
        row = session.scalar(select(Product).where(Product.epoch_id == epoch.epoch_id,
                                                   Product.name == product.name))
        if row is None:
            row = Product(epoch_id=epoch.epoch_id, name=product.name)
            session.add(row)
        row.stage, row.kind, row.media_type = stage, product.kind, MEDIA_TYPES.get(ext, "application/octet-stream")
        row.path, row.sha256, row.byte_size = ctx.paths.relative(path), digest, path.stat().st_size
        row.created_at, row.stats = now, product.stats
    for s in result.stabilisations:
        old = session.scalar(select(Stabilisation).where(Stabilisation.epoch_id == epoch.epoch_id,
                                                         Stabilisation.camera_key == s.camera_key))
        if old is not None:
            session.delete(old)
            session.flush()
        session.add(Stabilisation(epoch_id=epoch.epoch_id, camera_key=s.camera_key, omega_deg=s.omega_deg,
                                  phi_deg=s.phi_deg, kappa_deg=s.kappa_deg, inliers=s.inliers,
                                  residual_rms_px=s.residual_rms_px))
    if result.series:  # one set of series rows per epoch: values of points this run no longer measures go
        kept = {v.point_id for v in result.series}
        stored = session.scalars(select(SeriesValue).where(SeriesValue.epoch_id == epoch.epoch_id)).all()
        lock_points(session, kept | {old.point_id for old in stored})
        for old in stored:
            if old.point_id not in kept:
                session.delete(old)
        session.flush()
    add_series_values(session, epoch.epoch_id, epoch.t_utc, result.series)
    run.status, run.qc = "done", result.qc


def run_job(ctx: ServerContext, job: Job, worker: str) -> str:
    """Run every stage not yet done for the job's epoch; the epoch's final state for this attempt.

    Stages write into this attempt's folder; each result is committed only while the job's lease token is
    current (the fence), then its files are renamed into the epoch's folder. "lost" when the lease was lost:
    nothing of this attempt was committed after that.
    """
    token = job.lease_token
    if token is None:
        raise ValueError(f"job {job.id} has no lease token: claim it first")
    final = product_dir(ctx, job.epoch_id)
    attempt_folder = start_attempt(final, token)
    try:
        with JobHeartbeat(ctx, job.id, token, worker) as beat:
            return _run_stages(ctx, job.id, job.epoch_id, job.attempts, token, attempt_folder, beat)
    except LeaseLost as exc:
        log.warning("commit_refused", epoch=job.epoch_id, job=job.id, worker=worker, reason=str(exc))
        return "lost"
    finally:
        discard(attempt_folder)


def _run_stages(ctx: ServerContext, job_id: int, epoch_id: int, attempt: int, token: str, workdir: Path,
                beat: JobHeartbeat) -> str:
    cfg = ctx.config.processing
    final = product_dir(ctx, epoch_id)
    with transaction(ctx.sessions) as session:
        fence(session, job_id, token, now_utc())
        session.execute(update(StageRun).where(StageRun.epoch_id == epoch_id, StageRun.status == "running")
                        .values(status="abandoned", error="worker died or lease expired"))
        session.execute(update(Epoch).where(Epoch.id == epoch_id).values(state="processing"))
    epoch = build_context(ctx, epoch_id, attempt, workdir)
    results = dict(epoch.results)
    for stage in cfg.stages:
        if stage in results:
            continue
        if beat.lost.is_set():
            raise LeaseLost(f"job {job_id}: lease lost before stage {stage!r}")
        started = now_utc()
        with transaction(ctx.sessions) as session:
            fence(session, job_id, token, started)
            previous = session.scalar(select(func.max(StageRun.attempt)).where(StageRun.epoch_id == epoch_id,
                                                                               StageRun.stage == stage))
            run = StageRun(epoch_id=epoch_id, stage=stage, attempt=(previous or 0) + 1, status="running",
                           started_at=started)
            session.add(run)
        t0 = time.perf_counter()
        try:
            fn = resolve_stage(stage)
            with _time_limit(cfg.stage_timeout_s):
                result = fn(_with_results(epoch, results))
            if not isinstance(result, StageResult):
                raise TypeError(f"stage {stage!r} returned {type(result).__name__}, not StageResult")
            _check_products(epoch, stage, result)
            duration = time.perf_counter() - t0
            try:
                with transaction(ctx.sessions) as session:
                    fence(session, job_id, token, now_utc())
                    promote(workdir, final)
                    run = session.merge(run)
                    run.duration_s = duration
                    _store_result(ctx, session, epoch, run, stage, result, now_utc())
            except LeaseLost:
                _finish_stage(ctx, run, duration, "refused", "commit refused: the lease was lost")
                raise
            results[stage] = dict(result.qc)
            log.info("stage_done", epoch=epoch_id, stage=stage, duration_s=round(duration, 3))
        except LeaseLost:
            raise
        except Exception as exc:
            outcome = classify(exc)
            if outcome.verdict == "rejected":
                reason = f"{stage}: {outcome.reason}"
                with transaction(ctx.sessions) as session:
                    fence(session, job_id, token, now_utc())
                    _mark_stage(session, run, time.perf_counter() - t0, "failed", reason)
                    session.execute(update(Epoch).where(Epoch.id == epoch_id).values(
                        state="rejected", reason=reason, processed_at=now_utc(),
                        qc={"stages": results, "rejected_by": stage, "cause": outcome.cause}))
                    session.execute(update(Job).where(Job.id == job_id).values(
                        state="done", lease_until=None, lease_token=None, last_error=reason))
                log.warning("epoch_rejected", epoch=epoch_id, stage=stage, cause=outcome.cause,
                            reason=outcome.reason)
                return "rejected"
            error = f"{stage}: {outcome.reason}\n{traceback.format_exc(limit=8)}"
            with transaction(ctx.sessions) as session:
                fence(session, job_id, token, now_utc())
                _mark_stage(session, run, time.perf_counter() - t0, "failed", error)
                row = session.get(Job, job_id)
                assert row is not None
                state = fail(session, row, error, now_utc(), cfg.max_attempts, cfg.backoff_s)
                session.execute(update(Epoch).where(Epoch.id == epoch_id).values(
                    state="failed" if state == "failed" else "queued"))
            log.error("stage_failed", epoch=epoch_id, stage=stage, cause=outcome.cause, error=outcome.reason,
                      job_state=state)
            return "failed" if state == "failed" else "retry"
    with transaction(ctx.sessions) as session:
        fence(session, job_id, token, now_utc())
        historical = session.scalar(select(Job.batch_id).where(Job.id == job_id)) is not None
        done: dict[str, Any] = {"state": "done", "processed_at": now_utc(), "qc": {"stages": results}}
        if historical:  # a reprocessed archive epoch updates the series but raises no alert (batch summary)
            done["alerts_done"] = True
        session.execute(update(Epoch).where(Epoch.id == epoch_id).values(**done))
        session.execute(update(Job).where(Job.id == job_id).values(state="done", lease_until=None,
                                                                  lease_token=None))
    log.info("epoch_done", epoch=epoch_id)
    settle_reference(ctx, epoch_id, epoch.reference)
    return "done"


def _with_results(epoch: EpochContext, results: dict[str, dict[str, Any]]) -> EpochContext:
    from dataclasses import replace
    return replace(epoch, results=dict(results))


def _mark_stage(session: Any, run: StageRun, duration: float, status: str, error: str) -> None:
    row = session.merge(run)
    row.status, row.duration_s, row.error = status, duration, error[-4000:]


def _finish_stage(ctx: ServerContext, run: StageRun, duration: float, status: str, error: str) -> None:
    with transaction(ctx.sessions) as session:
        _mark_stage(session, run, duration, status, error)


def process_available(ctx: ServerContext, max_jobs: int | None = None, worker: str | None = None) -> list[str]:
    """Claim and run due jobs until none is left (or max_jobs ran); the outcome of each."""
    cfg = ctx.config.processing
    load_plugins(cfg.plugin_modules)
    name = worker or worker_name()
    register_worker(ctx, name, "local")
    outcomes: list[str] = []
    while max_jobs is None or len(outcomes) < max_jobs:
        job = claim_next(ctx, name)
        if job is None:
            break
        outcomes.append(run_job(ctx, job, name))
    return outcomes


def claim_next(ctx: ServerContext, worker: str) -> Job | None:
    """Retake the jobs of dead workers, then claim the next due job for this worker (None when idle)."""
    cfg = ctx.config.processing
    with transaction(ctx.sessions) as session:
        now = now_utc()
        alive(session, worker, now)  # fresh before it holds a job: its first beat is heartbeat_s away
        for job_id in release_dead_workers(session, now, cfg.worker_timeout_s):
            log.warning("dead_worker_lease_released", job=job_id)
        return claim(session, worker, now, cfg.lease_s)


def worker_loop(config_path: str, stop: threading.Event | Any | None = None) -> None:
    """A worker process: claim and run jobs until stopped (SIGTERM or the stop event)."""
    from shared.log import setup_logging
    ctx = ServerContext.open(config_path)
    setup_logging(ctx.config.log_level)
    stopping = threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stopping.set())
    preload_stages(ctx.config)  # the stages' modules (numpy, OpenCV, the pipeline) once, not in the first epoch
    name = worker_name()
    log.info("worker_started", worker=name)
    try:
        while not stopping.is_set() and not (stop is not None and stop.is_set()):
            if not process_available(ctx, max_jobs=1, worker=name):
                stopping.wait(ctx.config.processing.poll_interval_s)
    finally:
        worker_stopped(ctx, name)
        ctx.close()
