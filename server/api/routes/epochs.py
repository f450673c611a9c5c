"""Epochs, their products (with ETag/Last-Modified) and the latest displacement."""

from __future__ import annotations

from email.utils import format_datetime, parsedate_to_datetime
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path, Query, Request
from fastapi.responses import FileResponse, Response
from sqlalchemy import func, select

from server.api.deps import AdminDep, CtxDep, ProductName, ReadDep, SessionDep
from server.api.schemas import (
    CaptureOut,
    EpochDetail,
    EpochPage,
    EpochSummary,
    ErrorResponse,
    LatestDisplacement,
    PointValue,
    ProductOut,
    QueuedOut,
    ReferenceOut,
    StageRunOut,
)
from server.context import ServerContext, now_utc
from server.db.models import Capture, Epoch, Product, SeriesValue, StageRun
from server.db.session import transaction
from server.processing.queue import enqueue
from server.reference import promote_reference
from shared.errors import SlopewatchError

router = APIRouter(prefix="/api/v1", tags=["epochs"],
                   responses={401: {"model": ErrorResponse}, 403: {"model": ErrorResponse}})
PREFIX = "/api/v1"
EpochId = Annotated[int, Path(ge=1, le=2**62, description="epoch id")]
NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"model": ErrorResponse}}


def _product(p: Product) -> ProductOut:
    return ProductOut(name=p.name, kind=p.kind, media_type=p.media_type, byte_size=p.byte_size, sha256=p.sha256,
                      stage=p.stage, created_at=p.created_at, stats=p.stats,
                      url=f"{PREFIX}/epochs/{p.epoch_id}/products/{p.name}")


def _summary(e: Epoch) -> EpochSummary:
    return EpochSummary(id=e.id, t_utc=e.t_utc, complete=e.complete, state=e.state, is_reference=e.is_reference,
                        reason=e.reason, pair_dt_s=e.pair_dt_s, processed_at=e.processed_at,
                        url=f"{PREFIX}/epochs/{e.id}")


def _point(v: SeriesValue) -> PointValue:
    return PointValue(point_id=v.point_id, zone=v.zone, epoch_id=v.epoch_id, t_utc=v.t_utc,
                      displacement_m=v.displacement_m, dx_m=v.dx_m, dy_m=v.dy_m, dz_m=v.dz_m,
                      velocity_m_per_day=v.velocity_m_per_day, acceleration_m_per_day2=v.acceleration_m_per_day2,
                      velocity_sigma_m_per_day=v.velocity_sigma_m_per_day,
                      acceleration_sigma_m_per_day2=v.acceleration_sigma_m_per_day2, kinematics_note=v.kinematics_note)


@router.get("/epochs", response_model=EpochPage)
def list_epochs(session: SessionDep, ctx: CtxDep, _: ReadDep,
                limit: Annotated[int, Query(ge=1, le=500)] = 50,
                offset: Annotated[int, Query(ge=0, le=10_000_000)] = 0,
                state: Annotated[str | None, Query(max_length=16)] = None) -> EpochPage:
    """Epochs newest first, a page at a time."""
    limit = min(limit, ctx.config.api.page_size_max)
    query = select(Epoch)
    count = select(func.count()).select_from(Epoch)
    if state is not None:
        query, count = query.where(Epoch.state == state), count.where(Epoch.state == state)
    total = int(session.scalar(count) or 0)
    rows = session.scalars(query.order_by(Epoch.t_utc.desc(), Epoch.id.desc()).limit(limit).offset(offset)).all()
    nxt = None
    if offset + len(rows) < total:
        nxt = f"{PREFIX}/epochs?limit={limit}&offset={offset + limit}" + (f"&state={state}" if state else "")
    return EpochPage(items=[_summary(e) for e in rows], total=total, limit=limit, offset=offset, next=nxt)


@router.get("/epochs/{epoch_id}", response_model=EpochDetail, responses=NOT_FOUND)
def get_epoch(epoch_id: EpochId, session: SessionDep, _: ReadDep) -> EpochDetail:
    """One epoch: pictures, stage runs with timings and QC, and product download links."""
    e = session.get(Epoch, epoch_id)
    if e is None:
        raise HTTPException(404, f"epoch {epoch_id} does not exist")
    caps = session.scalars(select(Capture).where(Capture.epoch_id == epoch_id).order_by(Capture.camera_key)).all()
    runs = session.scalars(select(StageRun).where(StageRun.epoch_id == epoch_id).order_by(StageRun.id)).all()
    prods = session.scalars(select(Product).where(Product.epoch_id == epoch_id).order_by(Product.name)).all()
    return EpochDetail(
        **_summary(e).model_dump(), qc=e.qc,
        captures=[CaptureOut(capture_id=c.capture_id, station_id=c.station_id, camera_key=c.camera_key,
                             captured_at_utc=c.captured_at_utc, received_at_utc=c.received_at_utc,
                             sha256=c.sha256, byte_size=c.byte_size, width_px=c.width_px, height_px=c.height_px,
                             clock_offset_s=c.clock_offset_s) for c in caps],
        stages=[StageRunOut(stage=r.stage, attempt=r.attempt, status=r.status, started_at=r.started_at,
                            duration_s=r.duration_s, qc=r.qc, error=r.error) for r in runs],
        products=[_product(p) for p in prods])


@router.get("/epochs/{epoch_id}/products/{name:path}", responses={**NOT_FOUND, 304: {"description": "not modified"},
                                                              200: {"content": {"application/octet-stream": {}}}})
def get_product(epoch_id: EpochId, name: ProductName, request: Request, session: SessionDep, ctx: CtxDep,
                _: ReadDep) -> Response:
    """Download a product; ETag is its SHA-256, Last-Modified its creation time (conditional GET: 304)."""
    p = session.scalar(select(Product).where(Product.epoch_id == epoch_id, Product.name == name))
    if p is None:
        raise HTTPException(404, f"epoch {epoch_id} has no product {name!r}")
    etag = f'"{p.sha256}"'
    modified = format_datetime(p.created_at.replace(microsecond=0), usegmt=True)
    headers = {"ETag": etag, "Last-Modified": modified, "Cache-Control": "private, max-age=0, must-revalidate"}
    inm = request.headers.get("if-none-match")
    if inm is not None:
        if etag in [t.strip() for t in inm.split(",")] or inm.strip() == "*":
            return Response(status_code=304, headers=headers)
    elif (ims := request.headers.get("if-modified-since")) is not None:
        try:
            since = parsedate_to_datetime(ims)
        except (TypeError, ValueError):
            since = None
        if since is not None and since.tzinfo is not None and p.created_at.replace(microsecond=0) <= since:
            return Response(status_code=304, headers=headers)
    path = ctx.paths.resolve(p.path)
    if not path.is_file():
        raise HTTPException(410, f"product {name!r} of epoch {epoch_id} is recorded but its file is gone")
    return FileResponse(path, media_type=p.media_type, headers=headers, filename=p.name)


LATEST_TTL_S = 1.0


def latest_body(ctx: ServerContext) -> bytes | None:
    """The JSON of the newest processed epoch, or None when nothing was processed yet."""
    with ctx.sessions() as session:
        e = session.scalar(select(Epoch).where(Epoch.state == "done").order_by(Epoch.t_utc.desc()).limit(1))
        if e is None:
            return None
        prods = session.scalars(select(Product).where(Product.epoch_id == e.id).order_by(Product.name)).all()
        points = session.scalars(select(SeriesValue).where(SeriesValue.epoch_id == e.id)
                                 .order_by(SeriesValue.point_id)).all()
        links: dict[str, str] = {"epoch": f"{PREFIX}/epochs/{e.id}"}
        for kind in ("geotiff", "png", "geojson"):
            chosen = [p for p in prods if p.kind == kind]
            chosen.sort(key=lambda p: ("displacement" not in p.name, p.name))
            if chosen:
                links[kind] = _product(chosen[0]).url
        stats: dict[str, object] = {}
        for p in prods:
            if p.stats and "displacement" in p.name:
                stats[p.name] = p.stats
        if points:
            values = [abs(v.displacement_m) for v in points]
            stats["points"] = {"count": len(values), "max_abs_displacement_m": max(values)}
        latest = LatestDisplacement(epoch=e.id, time=e.t_utc, epoch_id=e.id, t_utc=e.t_utc, statistics=stats,
                                    points=[_point(v) for v in points], links=links,
                                    products=[_product(p) for p in prods])
        return latest.model_dump_json().encode()


@router.get("/displacement/latest", response_model=LatestDisplacement,
            responses={**NOT_FOUND, 304: {"description": "not modified"}})
async def latest_displacement(request: Request, _: ReadDep) -> Response:
    """The newest processed epoch: time, statistics, point values and links to GeoTIFF, PNG and GeoJSON.

    Rebuilt at most once per second (hazard dashboards poll it); carries an ETag.
    """
    entry = await request.app.state.latest.get()
    if entry.body is None:
        raise HTTPException(404, "no epoch has been processed yet")
    headers = {"ETag": entry.etag, "Cache-Control": f"private, max-age={LATEST_TTL_S:g}"}
    if request.headers.get("if-none-match") == entry.etag:
        return Response(status_code=304, headers=headers)
    return Response(entry.body, media_type="application/json", headers=headers)


@router.post("/epochs/{epoch_id}/reference", response_model=ReferenceOut,
             responses={**NOT_FOUND, 409: {"model": ErrorResponse}})
def promote(epoch_id: EpochId, ctx: CtxDep, _: AdminDep, reprocess_later: bool = False) -> ReferenceOut:
    """Make this epoch the reference (admin)."""
    try:
        requeued = promote_reference(ctx, epoch_id, reprocess_later=reprocess_later)
    except SlopewatchError as exc:
        raise HTTPException(404 if "does not exist" in str(exc) else 409, str(exc)) from None
    return ReferenceOut(reference_epoch_id=epoch_id, requeued=requeued)


@router.post("/epochs/{epoch_id}/reprocess", response_model=QueuedOut, responses=NOT_FOUND)
def reprocess(epoch_id: EpochId, ctx: CtxDep, _: AdminDep) -> QueuedOut:
    """Run every stage of this epoch again (admin)."""
    with transaction(ctx.sessions) as session:
        e = session.get(Epoch, epoch_id)
        if e is None:
            raise HTTPException(404, f"epoch {epoch_id} does not exist")
        enqueue(session, e, now_utc(), fresh=True)
        return QueuedOut(epoch_id=epoch_id, state=e.state)
