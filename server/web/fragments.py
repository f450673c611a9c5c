"""The parts of the pages that refresh by polling (status strip, active alerts, stations), built once a second.

One background build (server/status.py's SnapshotCache: single flight, stale-while-revalidate) reads the
database and renders every fragment for both roles; requests in between get bytes from memory, through the
ASGI fast path (server/web/fastpath.py) when the session cookie's token is in the token cache.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import desc, select

from server.context import ServerContext, now_utc
from server.db.models import Alert, AlertEvent, Notification, Stabilisation, Station, Telemetry
from server.status import SnapshotCache, Status, read_status
from server.web.render import render
from shared.log import get_logger

log = get_logger("server.web")

FRAGMENTS = ("status", "alerts", "stations")
ROLES = ("viewer", "operator")


@dataclass(frozen=True)
class StationRow:
    """What the stations table shows of one station."""

    id: str
    camera_key: str
    last_capture_at: datetime | None
    telemetry: dict[str, Any]
    spool_count: int | None
    spool_fraction: float | None
    rotation: dict[str, Any] | None
    upload_stale: bool
    telemetry_stale: bool


@dataclass(frozen=True)
class ActiveAlert:
    """An active alert with its newest acknowledgement, if any."""

    key: str
    rule: str
    subject: str
    level: str | None
    value: float | None
    message: str
    first_seen_at: datetime | None
    notified_at: datetime | None
    ack_by: str | None
    ack_at: datetime | None
    ack_comment: str | None


@dataclass(frozen=True)
class Fragments:
    """Rendered fragments by (name, role), and the status they were built from."""

    status: Status
    html: dict[tuple[str, str], bytes]


def spool_of(ctx: ServerContext, station_id: str) -> dict[str, Any] | None:
    """The spool ('queue') of the station's newest stored telemetry document, if any."""
    folder = ctx.paths.data_dir / "telemetry" / station_id
    try:
        newest = max((p for p in folder.glob("telemetry-*.json")), key=lambda p: p.name, default=None)
    except OSError:
        return None
    if newest is None:
        return None
    try:
        queue = json.loads(newest.read_text()).get("queue")
    except (OSError, ValueError):
        return None
    return queue if isinstance(queue, dict) else None


def read_stations(ctx: ServerContext, status: Status) -> list[StationRow]:
    """Every station's latest readings, spool and last rotation correction."""
    stale = {s.station_id: s for s in status.stations}
    out = []
    with ctx.sessions() as session:
        for st in session.scalars(select(Station).order_by(Station.id)).all():
            t = session.scalar(select(Telemetry).where(Telemetry.station_id == st.id)
                               .order_by(desc(Telemetry.t_utc)).limit(1))
            tele = {} if t is None else {
                "t_utc": t.t_utc, "battery_v": t.battery_v, "box_temperature_c": t.box_temperature_c,
                "camera_temperature_c": t.camera_temperature_c, "humidity_pct": t.humidity_pct,
                "signal_csq": t.signal_csq, "clock_offset_s": t.clock_offset_s}
            rot = session.scalar(select(Stabilisation).where(Stabilisation.camera_key == st.camera_key)
                                 .order_by(desc(Stabilisation.epoch_id)).limit(1))
            spool = spool_of(ctx, st.id) or {}
            s = stale.get(st.id)
            out.append(StationRow(
                st.id, st.camera_key, st.last_capture_at, tele, spool.get("count"), spool.get("fraction"),
                None if rot is None else {"epoch_id": rot.epoch_id, "omega_deg": rot.omega_deg,
                                          "phi_deg": rot.phi_deg, "kappa_deg": rot.kappa_deg,
                                          "inliers": rot.inliers, "residual_rms_px": rot.residual_rms_px},
                bool(s and s.upload_stale), bool(s and s.telemetry_stale)))
    return out


def read_active_alerts(ctx: ServerContext) -> list[ActiveAlert]:
    """Active alerts, highest level first, each with its newest acknowledgement since it became active."""
    from server.alerts.decision import RANK

    out = []
    with ctx.sessions() as session:
        for a in session.scalars(select(Alert).where(Alert.active.is_(True))).all():
            q = select(AlertEvent).where(AlertEvent.alert_key == a.key, AlertEvent.kind == "acknowledged")
            if a.first_seen_at is not None:
                q = q.where(AlertEvent.at_utc >= a.first_seen_at)
            ack = session.scalar(q.order_by(desc(AlertEvent.at_utc), desc(AlertEvent.id)).limit(1))
            out.append(ActiveAlert(a.key, a.rule, a.subject, a.level, a.value, a.message, a.first_seen_at,
                                   a.notified_at, ack.operator if ack else None, ack.at_utc if ack else None,
                                   ack.comment if ack else None))
    out.sort(key=lambda x: (-RANK.get(x.level or "", -1), x.key))
    return out


def alert_history(ctx: ServerContext, limit: int = 200) -> list[dict[str, Any]]:
    """The newest alert events with whether the e-mail that told of each went out."""
    with ctx.sessions() as session:
        rows = session.execute(select(AlertEvent, Notification.sent_at, Notification.subject)
                               .outerjoin(Notification, Notification.id == AlertEvent.notification_id)
                               .order_by(desc(AlertEvent.at_utc), desc(AlertEvent.id)).limit(limit)).all()
        return [{"at_utc": e.at_utc, "key": e.alert_key, "kind": e.kind, "level": e.level, "value": e.value,
                 "message": e.message, "operator": e.operator, "comment": e.comment,
                 "notification_id": e.notification_id, "mail_sent_at": sent, "mail_subject": subject}
                for e, sent, subject in rows]


def build_fragments(ctx: ServerContext, now: datetime | None = None) -> Fragments:
    """Read and render every fragment for both roles."""
    now = now or now_utc()
    status = read_status(ctx, now)
    alerts = read_active_alerts(ctx)
    stations = read_stations(ctx, status)
    html: dict[tuple[str, str], bytes] = {}
    for role in ROLES:
        common = {"now": now, "role": role, "refresh_s": ctx.config.web.refresh_s}
        html[("status", role)] = render("fragments/status.html", status=status, **common).encode()
        html[("alerts", role)] = render("fragments/alerts.html", alerts=alerts, **common).encode()
        html[("stations", role)] = render("fragments/stations.html", stations=stations, **common).encode()
    return Fragments(status, html)


class MapWarmer:
    """Makes the newest epoch's map (overlays from the full-resolution GeoTIFFs) once, in a background thread,
    so that the first person to open the map does not wait for it."""

    def __init__(self, ctx: ServerContext, overlays: Any) -> None:
        self.ctx = ctx
        self.overlays = overlays
        self.done: int | None = None
        self._lock = threading.Lock()

    def see(self, epoch_id: int | None) -> None:
        """Note the newest measured epoch; start making its map if that was not done yet."""
        with self._lock:
            if epoch_id is None or epoch_id == self.done:
                return
            self.done = epoch_id
        threading.Thread(target=self._warm, args=(epoch_id,), name="slopewatch-map-warm", daemon=True).start()

    def _warm(self, epoch_id: int) -> None:
        from server.db.models import Epoch
        from server.web.mapview import map_doc

        try:
            with self.ctx.sessions() as session:
                e = session.get(Epoch, epoch_id)
                if e is not None and not e.is_reference:
                    map_doc(self.ctx, session, e, self.overlays)
        except Exception as exc:  # the page makes it again on demand and reports there
            log.warning("map_warm_failed", epoch_id=epoch_id, error=repr(exc))


def fragment_cache(ctx: ServerContext, warmer: MapWarmer | None = None) -> SnapshotCache[Fragments]:
    """The shared cache of the fragments, for one app (noting each newest epoch to the map warmer)."""

    def build() -> Fragments:
        frags = build_fragments(ctx)
        if warmer is not None:
            warmer.see(frags.status.newest_epoch_id)
        return frags

    ttl_s = max(1.0, ctx.config.web.refresh_s / 3.0)  # pages poll every refresh_s; actions invalidate at once
    return SnapshotCache(build, ttl_s=ttl_s, max_age_s=3.0 * ttl_s)
