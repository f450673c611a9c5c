"""The pages (one URL each) and the data the page scripts read; every one needs a signed-in user."""

from __future__ import annotations

from datetime import UTC, date, datetime, timedelta
from typing import Annotated, Any

import anyio.from_thread
from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import HTMLResponse, JSONResponse, Response
from sqlalchemy import desc, func, select
from starlette.concurrency import run_in_threadpool

from server.api.deps import IdPath, ProductName, SessionDep
from server.api.routes import epochs as api_epochs
from server.api.routes import stations as api_stations
from server.context import ServerContext
from server.db.models import Epoch, Job, Product, SeriesValue, StageRun, Station, Telemetry
from server.web.auth import PageError, ViewerDep, WebUser
from server.web.fragments import FRAGMENTS, Fragments, alert_history
from server.web.mapview import LAYERS, OverlayCache, displacement_thresholds, layer_product, map_doc, overlay
from server.web.render import CSRF_SLOT, render

router = APIRouter(include_in_schema=False)
EpochId = Annotated[int, Path(ge=1, le=2**62)]
LayerName = Annotated[str, Path(pattern="^(" + "|".join(LAYERS) + ")$")]


async def fragments(request: Request) -> Fragments:
    """The current fragments (waiting for a build when there is none)."""
    f: Fragments = await request.app.state.web_fragments.get()
    return f


def fragments_in_thread(request: Request) -> Fragments:
    """The current fragments, from a handler running in the thread pool (one that reads the database itself)."""
    f: Fragments = anyio.from_thread.run(fragments, request)
    return f


def page(request: Request, user: WebUser, template: str, frags: Fragments, title: str,
         **values: Any) -> HTMLResponse:
    """A full page: the layout with the status strip, the user's CSRF value and the page's own content."""
    ctx: ServerContext = request.app.state.ctx
    role = user.role
    blocks = {name: frags.html[(name, role)].decode() for name in FRAGMENTS}
    html = render(template, user=user, title=title, fragments=blocks, refresh_s=ctx.config.web.refresh_s,
                  path=request.url.path, site_id=ctx.site.site_id, notice=request.query_params.get("done"),
                  **values)
    return HTMLResponse(html.replace(CSRF_SLOT, user.csrf))


@router.get("/", response_class=HTMLResponse)
async def overview(request: Request, user: ViewerDep) -> HTMLResponse:
    """Overview: status, active alerts, stations and links to the newest map."""
    return page(request, user, "overview.html", await fragments(request), "Overview")


@router.get("/web/fragments/{name}", response_class=HTMLResponse)
async def fragment(name: Annotated[str, Path(pattern="^(" + "|".join(FRAGMENTS) + ")$")], request: Request,
                   user: ViewerDep) -> HTMLResponse:
    """One refreshable part of the pages (htmx polls these)."""
    frags = await fragments(request)
    return HTMLResponse(frags.html[(name, user.role)])


def _epoch_or_404(session: SessionDep, epoch_id: int | None) -> Epoch | None:
    if epoch_id is None:
        return session.scalar(select(Epoch).where(Epoch.state == "done", Epoch.is_reference.is_(False))
                              .order_by(desc(Epoch.t_utc)).limit(1)) or \
            session.scalar(select(Epoch).where(Epoch.state == "done").order_by(desc(Epoch.t_utc)).limit(1))
    e = session.get(Epoch, epoch_id)
    if e is None:
        raise PageError(404, f"epoch {epoch_id} does not exist")
    return e


@router.get("/map", response_class=HTMLResponse)
def map_page(request: Request, user: ViewerDep, session: SessionDep,
                   epoch: Annotated[int | None, Query(ge=1, le=2**62)] = None) -> HTMLResponse:
    """The latest (or a chosen) epoch's displacement map."""
    ctx: ServerContext = request.app.state.ctx
    frags = fragments_in_thread(request)  # before this request's session holds the database
    e = _epoch_or_404(session, epoch)
    doc = None if e is None else map_doc(ctx, session, e, request.app.state.web_overlays)
    return page(request, user, "map.html", frags, "Map", doc=doc, epoch=e)


@router.get("/web/data/map/{epoch_id}.json")
def map_data(epoch_id: EpochId, request: Request, _: ViewerDep, session: SessionDep) -> JSONResponse:
    """The map script's document: layers with bounds and legends, arrows, virtual points, figures."""
    e = _epoch_or_404(session, epoch_id)
    assert e is not None
    doc = map_doc(request.app.state.ctx, session, e, request.app.state.web_overlays)
    return JSONResponse(doc.as_json())


@router.get("/web/overlays/{epoch_id}/{layer}.png")
def overlay_png(epoch_id: EpochId, layer: LayerName, request: Request, _: ViewerDep,
                      session: SessionDep) -> Response:
    """A layer of the map as a PNG at most 1024 px on a side (the full-resolution GeoTIFF stays on the server)."""
    ctx: ServerContext = request.app.state.ctx
    prods = {p.name: p for p in session.scalars(select(Product).where(Product.epoch_id == epoch_id)).all()}
    from server.web.mapview import frame_of

    p = layer_product(prods, layer, frame_of(ctx, prods))
    if p is None:
        raise PageError(404, f"epoch {epoch_id} has no {layer} layer")
    etag = f'"{p.sha256[:32]}-{layer}"'
    headers = {"ETag": etag, "Cache-Control": "private, max-age=3600"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    cache: OverlayCache = request.app.state.web_overlays
    ov = overlay(ctx, p, layer, cache)
    return Response(ov.png, media_type="image/png", headers=headers)


@router.get("/series", response_class=HTMLResponse)
async def series_index(request: Request, user: ViewerDep) -> HTMLResponse:
    """Every virtual point and zone with a link to its series."""
    ctx: ServerContext = request.app.state.ctx
    zones: dict[str, list[str]] = {}
    for p in ctx.site.virtual_points:
        if p.zone:
            zones.setdefault(p.zone, []).append(p.id)
    return page(request, user, "series_index.html", await fragments(request), "Series",
                points=ctx.site.virtual_points, zones=zones)


def _point_ids(ctx: ServerContext, kind: str, ident: str) -> list[str]:
    ids = [p.id for p in ctx.site.virtual_points if (p.id == ident if kind == "point" else p.zone == ident)]
    if not ids:
        raise PageError(404, f"site {ctx.site.site_id} has no virtual {kind} {ident!r}")
    return ids


@router.get("/series/{kind}/{ident}", response_class=HTMLResponse)
async def series_page(kind: Annotated[str, Path(pattern="^(point|zone)$")], ident: IdPath, request: Request,
                      user: ViewerDep) -> HTMLResponse:
    """Displacement, velocity with its band, acceleration and inverse velocity of a point or zone."""
    ctx: ServerContext = request.app.state.ctx
    ids = _point_ids(ctx, kind, ident)
    return page(request, user, "series.html", await fragments(request), f"Series {ident}", kind=kind,
                ident=ident, point_ids=ids)


def _series_doc(ctx: ServerContext, session: SessionDep, ids: list[str]) -> dict[str, Any]:
    zone_of = {p.id: p.zone for p in ctx.site.virtual_points}
    points = []
    for pid in ids:
        rows = session.scalars(select(SeriesValue).where(SeriesValue.point_id == pid)
                               .order_by(SeriesValue.t_utc)).all()
        sig = [getattr(v, "velocity_sigma_m_per_day", None) for v in rows]
        points.append({"id": pid, "t": [v.t_utc.timestamp() for v in rows],
                       "displacement_m": [v.displacement_m for v in rows],
                       "velocity_m_per_day": [v.velocity_m_per_day for v in rows],
                       "velocity_sigma_m_per_day": sig if any(s is not None for s in sig) else None,
                       "acceleration_m_per_day2": [v.acceleration_m_per_day2 for v in rows],
                       "thresholds": _thresholds(ctx, pid, zone_of.get(pid))})
    return {"points": points}


def _thresholds(ctx: ServerContext, pid: str, zone: str | None) -> dict[str, dict[str, float]]:
    from server.alerts.decision import LEVELS

    out: dict[str, dict[str, float]] = {}
    for rule in ctx.config.alerts.rules:
        if not (rule.point == pid or (zone is not None and rule.zone == zone)):
            continue
        q = out.setdefault(rule.quantity, {})
        for lv in LEVELS:
            t = getattr(rule, lv)
            if t is not None:
                q[lv] = min(q.get(lv, t), t)
    return out


@router.get("/web/data/series/{kind}/{ident}.json")
def series_data(kind: Annotated[str, Path(pattern="^(point|zone)$")], ident: IdPath, request: Request,
                _: ViewerDep, session: SessionDep) -> JSONResponse:
    """Series of a point or zone and the thresholds that apply, for the page's charts."""
    ctx: ServerContext = request.app.state.ctx
    return JSONResponse(_series_doc(ctx, session, _point_ids(ctx, kind, ident)))


@router.get("/web/series/{point_id}.csv")
def series_csv(point_id: IdPath, _: ViewerDep, session: SessionDep) -> Response:
    """A point's series as CSV: the REST API's own CSV (same columns), for a signed-in browser."""
    out = api_stations.point_series(point_id, session, "read", format="csv")
    assert isinstance(out, Response)
    out.headers["Content-Disposition"] = f'attachment; filename="{point_id}_series.csv"'
    return out


@router.get("/alerts", response_class=HTMLResponse)
async def alerts_page(request: Request, user: ViewerDep) -> HTMLResponse:
    """Active alerts (acknowledge with a comment: operators) and the history of every transition."""
    history = await run_in_threadpool(alert_history, request.app.state.ctx)
    return page(request, user, "alerts.html", await fragments(request), "Alerts", history=history)


@router.get("/stations", response_class=HTMLResponse)
async def stations_page(request: Request, user: ViewerDep) -> HTMLResponse:
    """Station health: battery, temperatures, signal, spool, clock offset, rotation correction."""
    return page(request, user, "stations.html", await fragments(request), "Stations")


@router.get("/web/data/stations/{station_id}.json")
def station_data(station_id: IdPath, _: ViewerDep, session: SessionDep,
                 days: Annotated[float, Query(gt=0, le=366)] = 14.0) -> JSONResponse:
    """A station's telemetry of the last days, oldest first, for the small series."""
    st = session.get(Station, station_id)
    if st is None:
        raise PageError(404, f"station {station_id!r} does not exist")
    newest = session.scalar(select(func.max(Telemetry.t_utc)).where(Telemetry.station_id == station_id))
    rows = [] if newest is None else session.scalars(
        select(Telemetry).where(Telemetry.station_id == station_id, Telemetry.t_utc >= newest - timedelta(days=days))
        .order_by(Telemetry.t_utc).limit(5000)).all()
    fields = ("battery_v", "box_temperature_c", "camera_temperature_c", "signal_csq", "clock_offset_s")
    doc: dict[str, Any] = {"t": [r.t_utc.timestamp() for r in rows]}
    for f in fields:
        doc[f] = [getattr(r, f) for r in rows]
    return JSONResponse(doc)


@router.get("/epochs", response_class=HTMLResponse)
def epochs_page(request: Request, user: ViewerDep, session: SessionDep,
                      day: Annotated[date | None, Query()] = None,
                      state: Annotated[str | None, Query(pattern="^(new|queued|processing|done|failed|skipped)$")]
                      = None) -> HTMLResponse:
    """Epochs of a day (default: the newest epoch's day) with state, reason and links."""
    frags = fragments_in_thread(request)  # before this request's session holds the database
    if day is None:
        newest = session.scalar(select(func.max(Epoch.t_utc)))
        day = newest.astimezone(UTC).date() if newest else datetime.now(UTC).date()
    start = datetime(day.year, day.month, day.day, tzinfo=UTC)
    q = select(Epoch).where(Epoch.t_utc >= start, Epoch.t_utc < start + timedelta(days=1))
    if state:
        q = q.where(Epoch.state == state)
    rows = session.scalars(q.order_by(desc(Epoch.t_utc)).limit(500)).all()
    jobs = {j.epoch_id: j for j in session.scalars(select(Job).where(Job.epoch_id.in_([e.id for e in rows])))}
    days = [d for (d,) in session.execute(select(func.min(Epoch.t_utc)).union_all(select(func.max(Epoch.t_utc))))]
    return page(request, user, "epochs.html", frags, "Epochs", epochs=rows, jobs=jobs, day=day,
                state=state, prev_day=day - timedelta(days=1), next_day=day + timedelta(days=1),
                span=[d for d in days if d is not None])


@router.get("/epochs/{epoch_id}", response_class=HTMLResponse)
def epoch_page(epoch_id: EpochId, request: Request, user: ViewerDep, session: SessionDep) -> HTMLResponse:
    """One epoch: state and why, stage runs, products (download) and previews; operator actions."""
    frags = fragments_in_thread(request)  # before this request's session holds the database
    e = _epoch_or_404(session, epoch_id)
    assert e is not None
    runs = session.scalars(select(StageRun).where(StageRun.epoch_id == epoch_id).order_by(StageRun.id)).all()
    prods = session.scalars(select(Product).where(Product.epoch_id == epoch_id).order_by(Product.name)).all()
    job = session.scalar(select(Job).where(Job.epoch_id == epoch_id))
    previews = [p for p in prods if p.kind == "png"]
    return page(request, user, "epoch.html", frags, f"Epoch {epoch_id}", epoch=e, runs=runs,
                products=prods, previews=previews, job=job)


@router.get("/web/products/{epoch_id}/{name:path}")
def product_file(epoch_id: EpochId, name: ProductName, request: Request, _: ViewerDep, session: SessionDep) -> Response:
    """Download a product for a signed-in browser (the REST API's own handler: ETag, 304, 410)."""
    return api_epochs.get_product(epoch_id, name, request, session, request.app.state.ctx, "read")


__all__ = ["displacement_thresholds", "router"]
