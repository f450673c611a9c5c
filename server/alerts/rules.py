"""Turn the database into observations: thresholds on the series of an epoch, and station health now."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.alerts.decision import Observation
from server.db.models import Epoch, SeriesValue, Stabilisation, Station, Telemetry
from shared.config.server import AlertsSection, ThresholdRule
from shared.config.site import SiteConfig

MOVEMENT_GROUP = "movement"
UNITS = {"displacement": "m", "velocity": "m/day", "acceleration": "m/day²"}
_FIELD = {"displacement": "displacement_m", "velocity": "velocity_m_per_day",
          "acceleration": "acceleration_m_per_day2"}
_SIGMA = {"velocity": "velocity_sigma_m_per_day", "acceleration": "acceleration_sigma_m_per_day2"}


def quantity_of(row: SeriesValue, quantity: str) -> tuple[float | None, float | None]:
    """A series value's alert quantity and its 1-sigma error (server.series_store: the robust series estimate).

    Velocity and acceleration come from server.pipeline.series.kinematics_at over the point's epochs, never from
    a difference of two epochs; None where the series is too thin to estimate them (the row says why).
    """
    value = getattr(row, _FIELD[quantity])
    sigma = getattr(row, _SIGMA[quantity]) if quantity in _SIGMA else None
    return (None if value is None else float(value)), (None if sigma is None else float(sigma))


def threshold_level(rule: ThresholdRule, value: float, sigma: float | None = None) -> str | None:
    """The highest level whose threshold |value| reaches (less rule.min_sigmas errors when sigma is known)."""
    reach = abs(value) - (rule.min_sigmas * sigma if sigma is not None else 0.0)
    level = None
    for name in ("attention", "alert", "alarm"):
        limit = getattr(rule, name)
        if limit is not None and reach >= limit:
            level = name
    return level


def threshold_observations(session: Session, alerts: AlertsSection, site: SiteConfig,
                           epoch_id: int) -> list[Observation]:
    """One observation per threshold rule and subject (point, or zone by its largest value) for an epoch."""
    rows = session.scalars(select(SeriesValue).where(SeriesValue.epoch_id == epoch_id)).all()
    by_point = {r.point_id: r for r in rows}
    zone_of = {p.id: p.zone for p in site.virtual_points}
    out: list[Observation] = []
    for rule in alerts.rules:
        if rule.point is not None:
            members = [rule.point]
            subject = rule.point
        else:
            members = [pid for pid, zone in zone_of.items() if zone == rule.zone]
            members += [r.point_id for r in rows if r.zone == rule.zone and r.point_id not in members]
            subject = f"zone:{rule.zone}"
        found = [(pid, *quantity_of(by_point[pid], rule.quantity)) for pid in members if pid in by_point]
        values = [(pid, v, sig) for pid, v, sig in found if v is not None]
        if not values:
            continue
        pid, value, sigma = max(values, key=lambda item: abs(item[1]) - rule.min_sigmas * (item[2] or 0.0))
        level = threshold_level(rule, value, sigma)
        unit = UNITS[rule.quantity]
        where = f"point {pid}" if rule.point else f"zone {rule.zone} (largest at {pid})"
        spread = "" if sigma is None else f" ± {sigma:.4f}"
        out.append(Observation(rule=rule.name, subject=subject, group=MOVEMENT_GROUP, level=level, value=value,
                               message=f"{rule.quantity} {value:+.4f}{spread} {unit} at {where}",
                               confirm=rule.confirm_epochs))
    return out


def health_observations(session: Session, alerts: AlertsSection, site: SiteConfig,
                        now: datetime) -> list[Observation]:
    """Station and processing health, evaluated now (no confirmation: the rules have their own windows)."""
    h = alerts.health
    out: list[Observation] = []

    def add(rule: str, subject: str, group: str, bad: bool, value: float | None, message: str) -> None:
        out.append(Observation(rule=rule, subject=subject, group=group, level=h.level if bad else None,
                               value=value, message=message, confirm=1))

    station_of_camera = {key: cam.station_id for key, cam in site.cameras.items()}
    for station in session.scalars(select(Station).order_by(Station.id)).all():
        group = f"station:{station.id}"
        last_pic = station.last_capture_at or station.created_at
        hours = (now - last_pic).total_seconds() / 3600.0
        add("no_pictures", station.id, group, hours > h.no_pictures_h, hours,
            f"no picture from {station.id} for {hours:.1f} h (limit {h.no_pictures_h:g} h)")
        tele = session.scalar(select(Telemetry).where(Telemetry.station_id == station.id)
                              .order_by(Telemetry.t_utc.desc()).limit(1))
        last_any = max(t for t in (last_pic, tele.t_utc if tele else None) if t is not None)
        silent_h = (now - last_any).total_seconds() / 3600.0
        add("station_offline", station.id, group, silent_h > h.offline_h, silent_h,
            f"{station.id} silent for {silent_h:.1f} h (limit {h.offline_h:g} h)")
        if tele is not None and tele.battery_v is not None:
            add("battery_low", station.id, group, tele.battery_v < h.battery_low_v, tele.battery_v,
                f"battery {tele.battery_v:.2f} V at {station.id} (limit {h.battery_low_v:g} V)")
        if tele is not None and tele.box_temperature_c is not None:
            t = tele.box_temperature_c
            add("temperature", station.id, group, not h.temperature_min_c <= t <= h.temperature_max_c, t,
                f"box temperature {t:.1f} °C at {station.id} "
                f"(range {h.temperature_min_c:g} to {h.temperature_max_c:g} °C)")
        doc = session.scalar(select(Telemetry).where(Telemetry.station_id == station.id,
                                                     Telemetry.source == "telemetry")
                             .order_by(Telemetry.t_utc.desc()).limit(1))  # the station's own status document
        if doc is not None:
            free = None if doc.spool_free_bytes is None else doc.spool_free_bytes / 1e6
            free_text = "unknown" if free is None else f"{free:.1f} MB"
            add("spool_full", station.id, group, doc.spool_write_error is not None, free,
                f"{station.id} cannot store its pictures: spool write failed ({doc.spool_write_error}; "
                f"{free_text} free); the camera is fine, free the box's spool disk"
                if doc.spool_write_error is not None else f"{station.id} stores its pictures")
    for camera_key in sorted(site.cameras):
        group = f"station:{station_of_camera[camera_key]}"
        stabs = session.execute(
            select(Stabilisation).join(Epoch, Epoch.id == Stabilisation.epoch_id)
            .where(Stabilisation.camera_key == camera_key).order_by(Epoch.t_utc.desc()).limit(2)
        ).scalars().all()
        if stabs:
            latest = stabs[0]
            add("inlier_collapse", camera_key, group, latest.inliers < h.min_inliers, float(latest.inliers),
                f"{latest.inliers} stabilisation inliers for camera {camera_key} (minimum {h.min_inliers})")
        if len(stabs) == 2:
            a, b = stabs
            jump = max(abs(a.omega_deg - b.omega_deg), abs(a.phi_deg - b.phi_deg), abs(a.kappa_deg - b.kappa_deg))
            add("rotation_jump", camera_key, group, jump > h.rotation_jump_deg, jump,
                f"camera {camera_key} box rotated {jump:.4f}° between epochs (limit {h.rotation_jump_deg:g}°)")
    recent = session.scalars(select(Epoch.complete).order_by(Epoch.t_utc.desc()).limit(h.incomplete_epochs)).all()
    if len(recent) == h.incomplete_epochs:
        bad = not any(recent)
        add("incomplete_epochs", site.site_id, "site", bad, float(sum(1 for c in recent if not c)),
            f"the last {h.incomplete_epochs} epochs lack a left or right picture")
    finished = session.execute(select(Epoch.state, Epoch.reason).where(Epoch.state.in_(("done", "rejected", "failed")))
                               .order_by(Epoch.t_utc.desc()).limit(h.no_measurement_epochs)).all()
    if len(finished) == h.no_measurement_epochs:
        refused = [reason or state for state, reason in finished if state != "done"]
        add("no_measurement", site.site_id, "site", len(refused) == len(finished), float(len(refused)),
            f"no measurement for {h.no_measurement_epochs} epochs (latest: {refused[0] if refused else 'ok'})")
    return out
