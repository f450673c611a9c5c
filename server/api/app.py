"""The FastAPI application: routes, JSON errors with a reason, /health and Prometheus /metrics."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from sqlalchemy import func, select, text
from sqlalchemy.exc import SQLAlchemyError
from starlette.exceptions import HTTPException as StarletteHTTPException

from server.api.deps import FailureLimiter, ReadDep, SessionDep, TokenCache, require_read
from server.api.fastpath import LatestCache, LatestFastPath
from server.api.routes import alerts, epochs, stations
from server.api.schemas import ErrorResponse, HealthOut, IngestHealthOut
from server.context import ServerContext, now_utc
from server.db.models import Alert, Capture, Epoch, Job, Notification, Quarantined, StageRun, Station
from server.ingest.status import ingest_health
from server.status import STATUS_MAX_AGE_S, status_cache
from server.web.app import mount_web
from server.web.fastpath import WebFastPath
from shared import __version__
from shared.log import get_logger

log = get_logger("server.api")


def _error(status: int, reason: str, detail: Any = None, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": {"status": status, "reason": reason, "detail": detail}}, status_code=status,
                        headers=headers)


HEALTH_MAX_AGE_S = STATUS_MAX_AGE_S  # a dead database shows as 503 within this


def health_body(ctx: ServerContext) -> bytes:
    """The /health document from the database (raises SQLAlchemyError when it is unreachable)."""
    with ctx.sessions() as session:
        session.execute(text("select 1"))
        queue = dict(session.execute(select(Job.state, func.count()).group_by(Job.state)).all())
        last = session.scalar(select(func.max(Station.last_capture_at)))
        reference = session.scalar(select(Epoch.id).where(Epoch.is_reference.is_(True)))
    found = ingest_health(ctx.paths.data_dir)
    ingest = IngestHealthOut.model_validate(found) if found is not None else None
    status = "degraded" if ingest is not None and ingest.problem_count else "ok"
    return HealthOut(status=status, database="ok", queue={str(k): int(v) for k, v in queue.items()},
                     last_capture_at=last, reference_epoch_id=reference, ingest=ingest).model_dump_json().encode()


def create_app(ctx: ServerContext) -> WebFastPath:
    """The API and the web pages bound to a server context (FastAPI, behind the fast paths for
    displacement/latest, /health and the page fragments)."""
    app = FastAPI(title="slopewatch", version=__version__,
                  description="Landslide monitoring by fixed-base stereo photogrammetry: displacement, epochs, "
                              "stations, series and alerts. Send `Authorization: Bearer <token>`.",
                  responses={422: {"model": ErrorResponse}, 500: {"model": ErrorResponse}})
    app.state.ctx = ctx
    app.state.tokens = TokenCache()
    app.state.auth_failures = FailureLimiter()
    app.state.latest = LatestCache(lambda: epochs.latest_body(ctx), epochs.LATEST_TTL_S, 10 * epochs.LATEST_TTL_S)
    app.state.status = status_cache(ctx, lambda c: health_body(c))  # /health and the web pages' status strip

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return _error(exc.status_code, str(exc.detail), headers=getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        first = errors[0] if errors else {}
        where = ".".join(str(p) for p in first.get("loc", ()))
        reason = f"{where}: {first.get('msg', 'invalid request')}" if where else "invalid request"
        detail = [{"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg"))} for e in errors]
        return _error(422, reason, detail)

    @app.exception_handler(SQLAlchemyError)
    async def _db_error(_request: Request, exc: SQLAlchemyError) -> JSONResponse:
        log.error("database_error", error=str(exc))
        return _error(503, "database unavailable, try again")

    @app.exception_handler(Exception)
    async def _any_error(_request: Request, exc: Exception) -> JSONResponse:
        log.error("internal_error", error=repr(exc))
        return _error(500, "internal error")

    app.include_router(epochs.router)
    app.include_router(stations.router)
    app.include_router(alerts.router)

    health_auth = [] if ctx.config.api.public_health else [Depends(require_read)]

    @app.get("/health", response_model=HealthOut, tags=["operations"], dependencies=health_auth,
             responses={503: {"model": ErrorResponse}})
    async def health(request: Request) -> Response:
        """Liveness: database reachable, queue depth, newest picture (public unless configured otherwise).

        Read from the status snapshot (server/status.py: rebuilt at most once per second, at most a few
        seconds old), so a flood of probes costs the database nothing more.
        """
        try:
            snapshot = await request.app.state.status.get()
        except SQLAlchemyError:
            raise HTTPException(503, "database unreachable") from None
        return Response(snapshot.health, media_type="application/json")

    @app.get("/metrics", response_class=PlainTextResponse, tags=["operations"],
             responses={200: {"content": {"text/plain": {}}}, 401: {"model": ErrorResponse}})
    def metrics(session: SessionDep, _: ReadDep) -> PlainTextResponse:
        """Prometheus text exposition: counts of captures, epochs, jobs, quarantined inputs, alerts, mail."""
        return PlainTextResponse(render_metrics(session), media_type="text/plain; version=0.0.4")

    mount_web(app, ctx)
    return WebFastPath(LatestFastPath(app))


def _line(name: str, value: float, labels: dict[str, str] | None = None) -> str:
    if labels:
        inner = ",".join(f'{k}="{v.replace(chr(92), chr(92) * 2).replace(chr(34), chr(92) + chr(34))}"'
                         for k, v in sorted(labels.items()))
        return f"{name}{{{inner}}} {value:g}"
    return f"{name} {value:g}"


def render_metrics(session: Any) -> str:
    """The metrics in Prometheus text format 0.0.4."""
    out: list[str] = []

    def family(name: str, kind: str, help_text: str, samples: Sequence[tuple[dict[str, str] | None, float]]) -> None:
        out.append(f"# HELP {name} {help_text}")
        out.append(f"# TYPE {name} {kind}")
        out.extend(_line(name, v, labels) for labels, v in samples)

    family("slopewatch_captures_total", "counter", "Pictures stored, by station.",
           [({"station": s}, n) for s, n in session.execute(
               select(Capture.station_id, func.count()).group_by(Capture.station_id)).all()])
    family("slopewatch_quarantined_total", "counter", "Inputs refused by ingest, by reason code.",
           [({"code": c}, n) for c, n in session.execute(
               select(Quarantined.code, func.count()).group_by(Quarantined.code)).all()])
    family("slopewatch_epochs", "gauge", "Epochs by processing state.",
           [({"state": s}, n) for s, n in session.execute(
               select(Epoch.state, func.count()).group_by(Epoch.state)).all()])
    family("slopewatch_jobs", "gauge", "Processing jobs by state.",
           [({"state": s}, n) for s, n in session.execute(
               select(Job.state, func.count()).group_by(Job.state)).all()])
    family("slopewatch_alerts_active", "gauge", "Active alerts by level.",
           [({"level": lv or "none"}, n) for lv, n in session.execute(
               select(Alert.level, func.count()).where(Alert.active.is_(True)).group_by(Alert.level))
            .all()])
    stage_rows = session.execute(select(StageRun.stage, func.count(), func.sum(StageRun.duration_s))
                                 .where(StageRun.status == "done").group_by(StageRun.stage)).all()
    family("slopewatch_stage_duration_seconds_sum", "counter", "Total run time of finished stages.",
           [({"stage": st}, float(total or 0.0)) for st, _, total in stage_rows])
    family("slopewatch_stage_duration_seconds_count", "counter", "Finished stage runs.",
           [({"stage": st}, n) for st, n, _ in stage_rows])
    unsent = session.scalar(select(func.count()).select_from(Notification).where(Notification.sent_at.is_(None)))
    family("slopewatch_notifications_unsent", "gauge", "E-mails waiting in the outbox.", [(None, int(unsent or 0))])
    now = now_utc()
    ages = []
    for station_id, last in session.execute(select(Station.id, Station.last_capture_at)).all():
        if last is not None:
            ages.append(({"station": station_id}, (now - last).total_seconds()))
    family("slopewatch_last_capture_age_seconds", "gauge", "Seconds since the newest picture, by station.", ages)
    return "\n".join(out) + "\n"
