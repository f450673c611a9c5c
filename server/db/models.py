"""SQLAlchemy 2.x models: stations, cameras, captures, epochs, jobs, products, series, telemetry, alerts."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column
from sqlalchemy.types import TypeDecorator

NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}



class UtcDateTime(TypeDecorator[datetime]):
    """Aware UTC datetimes on every backend (SQLite keeps no zone: store naive UTC, read back aware)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        """Refuse naive times; store UTC."""
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to the database; use aware UTC")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        """Return aware UTC."""
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


UTC_TIME = UtcDateTime()


class Base(DeclarativeBase):
    """Declarative base with a constraint naming convention (stable migrations on both backends)."""

    metadata = MetaData(naming_convention=NAMING)
    type_annotation_map: ClassVar[dict[Any, Any]] = {dict[str, Any]: JSON, datetime: UTC_TIME}


class Station(Base):
    """A camera box as seen by the server."""

    __tablename__ = "stations"
    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    camera_key: Mapped[str] = mapped_column(String(64), doc="key of its camera in site.toml [cameras]")
    created_at: Mapped[datetime]
    last_capture_at: Mapped[datetime | None]
    last_telemetry_at: Mapped[datetime | None]


class Camera(Base):
    """A camera of a station with the image size the site file promises."""

    __tablename__ = "cameras"
    __table_args__ = (UniqueConstraint("station_id", "camera_id"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    station_id: Mapped[str] = mapped_column(ForeignKey("stations.id"))
    camera_id: Mapped[str] = mapped_column(String(32))
    camera_key: Mapped[str] = mapped_column(String(64))
    width_px: Mapped[int]
    height_px: Mapped[int]


class Epoch(Base):
    """A left/right pair taken at (nearly) the same time, or an incomplete one."""

    __tablename__ = "epochs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    t_utc: Mapped[datetime] = mapped_column(index=True, doc="mean capture time of the pair")
    complete: Mapped[bool] = mapped_column(Boolean)
    reason: Mapped[str | None] = mapped_column(Text, doc="why incomplete")
    pair_dt_s: Mapped[float | None] = mapped_column(Float, doc="right minus left capture time, s")
    state: Mapped[str] = mapped_column(String(16), default="new", doc="new|queued|processing|done|failed|skipped")
    is_reference: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime]
    processed_at: Mapped[datetime | None]
    qc: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    alerts_done: Mapped[bool] = mapped_column(Boolean, default=False, doc="threshold rules evaluated")


class Capture(Base):
    """One picture received, archived and recorded; idempotent on (station, capture id, sha256)."""

    __tablename__ = "captures"
    __table_args__ = (UniqueConstraint("station_id", "capture_id"), Index("ix_captures_epoch", "epoch_id"))
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    station_id: Mapped[str] = mapped_column(ForeignKey("stations.id"))
    camera_id: Mapped[str] = mapped_column(String(32))
    camera_key: Mapped[str] = mapped_column(String(64))
    capture_id: Mapped[str] = mapped_column(String(96))
    sha256: Mapped[str] = mapped_column(String(64), index=True)
    captured_at_utc: Mapped[datetime] = mapped_column(index=True)
    received_at_utc: Mapped[datetime]
    archive_path: Mapped[str] = mapped_column(Text, doc="relative to the data dir")
    byte_size: Mapped[int]
    width_px: Mapped[int]
    height_px: Mapped[int]
    clock_offset_s: Mapped[float]
    sidecar: Mapped[dict[str, Any]] = mapped_column(JSON)
    epoch_id: Mapped[int | None] = mapped_column(ForeignKey("epochs.id"))


class Quarantined(Base):
    """An input refused by ingest, kept under quarantine/ with its reason."""

    __tablename__ = "quarantined"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    station_id: Mapped[str] = mapped_column(String(64), doc="inbox folder name (may be unknown)")
    file_name: Mapped[str] = mapped_column(Text)
    reason: Mapped[str] = mapped_column(Text)
    code: Mapped[str] = mapped_column(String(32))
    path: Mapped[str] = mapped_column(Text, doc="relative to the data dir")
    at_utc: Mapped[datetime]


class Job(Base):
    """A durable processing job for one epoch: claimed with a lease, retried with backoff."""

    __tablename__ = "jobs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    epoch_id: Mapped[int] = mapped_column(ForeignKey("epochs.id"), unique=True)
    state: Mapped[str] = mapped_column(String(16), index=True, doc="queued|running|done|failed")
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    next_run_at: Mapped[datetime]
    lease_until: Mapped[datetime | None]
    lease_token: Mapped[str | None] = mapped_column(String(32), doc="the claim's token; a commit must present it")
    priority: Mapped[int] = mapped_column(Integer, default=0, doc="claimed lowest first: 0 live, 10 archive, 20 low")
    batch_id: Mapped[int | None] = mapped_column(ForeignKey("batches.id"), index=True,
                                                 doc="the reprocessing batch that queued it (None: live)")
    worker: Mapped[str | None] = mapped_column(String(64))
    last_error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime]
    updated_at: Mapped[datetime]


class Batch(Base):
    """A reprocessing batch (`slopewatch server reprocess`): the archive epochs of a time range, queued at once."""

    __tablename__ = "batches"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    created_at: Mapped[datetime]
    from_utc: Mapped[datetime]
    to_utc: Mapped[datetime] = mapped_column(doc="exclusive")
    stages: Mapped[list[str]] = mapped_column(JSON, doc="the stages re-run")
    priority: Mapped[str] = mapped_column(String(16), doc="normal|low")
    total: Mapped[int] = mapped_column(Integer, doc="epochs queued")
    state: Mapped[str] = mapped_column(String(16), default="running", doc="running|finished")
    finished_at: Mapped[datetime | None]
    summary: Mapped[str | None] = mapped_column(Text, doc="the one line said instead of alert mail")


class Worker(Base):
    """A worker process (host:pid) and its heartbeat: a running job whose worker went silent is retaken."""

    __tablename__ = "workers"
    name: Mapped[str] = mapped_column(String(64), primary_key=True, doc="host:pid")
    host: Mapped[str] = mapped_column(String(64))
    pid: Mapped[int] = mapped_column(Integer)
    executor: Mapped[str] = mapped_column(String(16), doc="local|celery")
    started_at: Mapped[datetime]
    seen_at: Mapped[datetime] = mapped_column(doc="last heartbeat")
    stopped_at: Mapped[datetime | None] = mapped_column(doc="set when it stopped cleanly")


class StageRun(Base):
    """One stage of one epoch: timing, QC and outcome; a done stage is not rerun on resume."""

    __tablename__ = "stage_runs"
    __table_args__ = (UniqueConstraint("epoch_id", "stage", "attempt"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    epoch_id: Mapped[int] = mapped_column(ForeignKey("epochs.id"), index=True)
    stage: Mapped[str] = mapped_column(String(128))
    attempt: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16), doc="running|done|failed")
    started_at: Mapped[datetime]
    duration_s: Mapped[float | None] = mapped_column(Float)
    qc: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    error: Mapped[str | None] = mapped_column(Text)


class Product(Base):
    """A file a stage wrote for an epoch: path under the data dir plus statistics."""

    __tablename__ = "products"
    __table_args__ = (UniqueConstraint("epoch_id", "name"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    epoch_id: Mapped[int] = mapped_column(ForeignKey("epochs.id"), index=True)
    stage: Mapped[str] = mapped_column(String(128))
    name: Mapped[str] = mapped_column(String(128), doc="e.g. displacement.tif")
    kind: Mapped[str] = mapped_column(String(32), doc="geotiff|png|geojson|csv|ply|las|json|...")
    media_type: Mapped[str] = mapped_column(String(64))
    path: Mapped[str] = mapped_column(Text, doc="relative to the data dir")
    sha256: Mapped[str] = mapped_column(String(64))
    byte_size: Mapped[int]
    created_at: Mapped[datetime]
    stats: Mapped[dict[str, Any] | None] = mapped_column(JSON)


class Stabilisation(Base):
    """The rotation found by stabilising one camera's image of an epoch against its reference."""

    __tablename__ = "stabilisations"
    __table_args__ = (UniqueConstraint("epoch_id", "camera_key"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    epoch_id: Mapped[int] = mapped_column(ForeignKey("epochs.id"))
    camera_key: Mapped[str] = mapped_column(String(64))
    omega_deg: Mapped[float] = mapped_column(Float)
    phi_deg: Mapped[float] = mapped_column(Float)
    kappa_deg: Mapped[float] = mapped_column(Float)
    inliers: Mapped[int] = mapped_column(Integer)
    residual_rms_px: Mapped[float] = mapped_column(Float)


class SeriesValue(Base):
    """Displacement of one virtual point at one epoch, with velocity and acceleration."""

    __tablename__ = "series"
    __table_args__ = (UniqueConstraint("point_id", "epoch_id"), Index("ix_series_point_t", "point_id", "t_utc"))
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    point_id: Mapped[str] = mapped_column(String(64))
    zone: Mapped[str | None] = mapped_column(String(64))
    epoch_id: Mapped[int] = mapped_column(ForeignKey("epochs.id"))
    t_utc: Mapped[datetime]
    dx_m: Mapped[float | None] = mapped_column(Float)
    dy_m: Mapped[float | None] = mapped_column(Float)
    dz_m: Mapped[float | None] = mapped_column(Float)
    displacement_m: Mapped[float] = mapped_column(Float)
    velocity_m_per_day: Mapped[float | None] = mapped_column(Float)
    acceleration_m_per_day2: Mapped[float | None] = mapped_column(Float)
    velocity_sigma_m_per_day: Mapped[float | None] = mapped_column(Float)
    acceleration_sigma_m_per_day2: Mapped[float | None] = mapped_column(Float)
    kinematics_note: Mapped[str | None] = mapped_column(String(200), doc="why velocity/acceleration are missing")


class Telemetry(Base):
    """Sensor readings of a station (from sidecars or telemetry messages)."""

    __tablename__ = "telemetry"
    __table_args__ = (Index("ix_telemetry_station_t", "station_id", "t_utc"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    station_id: Mapped[str] = mapped_column(ForeignKey("stations.id"))
    t_utc: Mapped[datetime]
    source: Mapped[str] = mapped_column(String(16), doc="sidecar|telemetry")
    battery_v: Mapped[float | None] = mapped_column(Float)
    box_temperature_c: Mapped[float | None] = mapped_column(Float)
    camera_temperature_c: Mapped[float | None] = mapped_column(Float)
    humidity_pct: Mapped[float | None] = mapped_column(Float)
    signal_csq: Mapped[int | None] = mapped_column(Integer)
    clock_offset_s: Mapped[float | None] = mapped_column(Float)
    spool_write_error: Mapped[str | None] = mapped_column(Text, doc="the box could not store a picture: why")
    spool_free_bytes: Mapped[int | None] = mapped_column(BigInteger, doc="free bytes on the spool at that failure")


class Alert(Base):
    """The stored state of one alert key (rule + subject): what the decision function reads and writes."""

    __tablename__ = "alerts"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    key: Mapped[str] = mapped_column(String(200), unique=True)
    rule: Mapped[str] = mapped_column(String(64))
    subject: Mapped[str] = mapped_column(String(128))
    group: Mapped[str] = mapped_column(String(128))
    active: Mapped[bool] = mapped_column(Boolean, default=False)
    level: Mapped[str | None] = mapped_column(String(16))
    history: Mapped[dict[str, Any]] = mapped_column(JSON, doc="recent levels, for confirmation")
    value: Mapped[float | None] = mapped_column(Float)
    message: Mapped[str] = mapped_column(Text, default="")
    first_seen_at: Mapped[datetime | None]
    last_change_at: Mapped[datetime | None]
    notified_at: Mapped[datetime | None]
    notified_level: Mapped[str | None] = mapped_column(String(16))
    resolved_at: Mapped[datetime | None]


class Notification(Base):
    """An e-mail in the outbox; sent exactly once, retried while the SMTP server is down."""

    __tablename__ = "notifications"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    group: Mapped[str] = mapped_column(String(128))
    kind: Mapped[str] = mapped_column(String(16), doc="first|escalated|repeat|resolved|update")
    subject: Mapped[str] = mapped_column(Text)
    body: Mapped[str] = mapped_column(Text)
    recipients: Mapped[dict[str, Any]] = mapped_column(JSON)
    attachment_path: Mapped[str | None] = mapped_column(Text)
    alert_keys: Mapped[dict[str, Any]] = mapped_column(JSON)
    message_id: Mapped[str] = mapped_column(String(200), unique=True)
    created_at: Mapped[datetime]
    next_attempt_at: Mapped[datetime]
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    sent_at: Mapped[datetime | None]
    last_error: Mapped[str | None] = mapped_column(Text)


class ApiToken(Base):
    """An API token, stored as its SHA-256 only."""

    __tablename__ = "api_tokens"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[str] = mapped_column(String(8), doc="read|admin")
    token_sha256: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime]
    revoked_at: Mapped[datetime | None]
    expires_at: Mapped[datetime | None] = mapped_column(doc="refused from this time on; None = never expires")


class AlertEvent(Base):
    """One transition of an alert key (new, escalated, lowered, repeated, resolved) or an acknowledgement."""

    __tablename__ = "alert_events"
    __table_args__ = (Index("ix_alert_events_key_at", "alert_key", "at_utc"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    alert_key: Mapped[str] = mapped_column(String(200), doc="rule/subject, as alerts.key")
    rule: Mapped[str] = mapped_column(String(64))
    subject: Mapped[str] = mapped_column(String(128))
    group: Mapped[str] = mapped_column(String(128))
    kind: Mapped[str] = mapped_column(String(16), doc="new|escalated|lowered|repeated|resolved|acknowledged")
    level: Mapped[str | None] = mapped_column(String(16), doc="level after the transition")
    value: Mapped[float | None] = mapped_column(Float)
    message: Mapped[str] = mapped_column(Text, default="")
    at_utc: Mapped[datetime] = mapped_column(index=True)
    notification_id: Mapped[int | None] = mapped_column(ForeignKey("notifications.id"),
                                                        doc="the e-mail that told of it, if any")
    operator: Mapped[str | None] = mapped_column(String(64), doc="token name of who acknowledged")
    comment: Mapped[str | None] = mapped_column(Text)
