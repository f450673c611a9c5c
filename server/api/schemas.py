"""Response models: they make the OpenAPI schema complete and the JSON stable."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, Field


class ErrorBody(BaseModel):
    """Every error response."""

    status: int
    reason: str
    detail: Any | None = None


class ErrorResponse(BaseModel):
    """Envelope of an error."""

    error: ErrorBody


class ProductOut(BaseModel):
    """A product file of an epoch."""

    name: str
    kind: str
    media_type: str
    byte_size: int
    sha256: str
    stage: str
    created_at: datetime
    stats: dict[str, Any] | None = None
    url: str


class CaptureOut(BaseModel):
    """A picture of an epoch."""

    capture_id: str
    station_id: str
    camera_key: str
    captured_at_utc: datetime
    received_at_utc: datetime
    sha256: str
    byte_size: int
    width_px: int
    height_px: int
    clock_offset_s: float


class StageRunOut(BaseModel):
    """One stage attempt: timing and QC."""

    stage: str
    attempt: int
    status: str
    started_at: datetime
    duration_s: float | None = None
    qc: dict[str, Any] | None = None
    error: str | None = None


class EpochSummary(BaseModel):
    """An epoch in a list."""

    id: int
    t_utc: datetime
    complete: bool
    state: str
    is_reference: bool
    reason: str | None = None
    pair_dt_s: float | None = None
    processed_at: datetime | None = None
    url: str


class EpochDetail(EpochSummary):
    """One epoch with its pictures, stage runs and products."""

    qc: dict[str, Any] | None = None
    captures: list[CaptureOut]
    stages: list[StageRunOut]
    products: list[ProductOut]


class EpochPage(BaseModel):
    """A page of epochs, newest first."""

    items: list[EpochSummary]
    total: int
    limit: int
    offset: int
    next: str | None = Field(default=None, description="URL of the next page, if any")


class PointValue(BaseModel):
    """A virtual point's displacement at one epoch."""

    point_id: str
    zone: str | None = None
    epoch_id: int
    t_utc: datetime
    displacement_m: float
    dx_m: float | None = None
    dy_m: float | None = None
    dz_m: float | None = None
    velocity_m_per_day: float | None = None
    acceleration_m_per_day2: float | None = None
    velocity_sigma_m_per_day: float | None = Field(default=None, description="1-sigma error of the velocity")
    acceleration_sigma_m_per_day2: float | None = Field(default=None,
                                                        description="1-sigma error of the acceleration")
    kinematics_note: str | None = Field(default=None, description="why velocity or acceleration is missing")


class LatestDisplacement(BaseModel):
    """The newest processed epoch with displacement products (epoch and time as named in the API contract)."""

    epoch: int = Field(description="id of the epoch (GET /api/v1/epochs/{epoch})")
    time: datetime = Field(description="UTC time of the epoch (mid-time of its picture pair)")
    epoch_id: int = Field(description="same as epoch")
    t_utc: datetime = Field(description="same as time")
    statistics: dict[str, Any]
    points: list[PointValue]
    links: dict[str, str]
    products: list[ProductOut]


class SeriesOut(BaseModel):
    """A virtual point's time series."""

    point_id: str
    values: list[PointValue]


class StationOut(BaseModel):
    """A station and its latest state."""

    id: str
    camera_key: str
    last_capture_at: datetime | None = None
    last_telemetry_at: datetime | None = None
    captures: int
    latest: TelemetryOut | None = None


class TelemetryOut(BaseModel):
    """One set of sensor readings."""

    t_utc: datetime
    source: str
    battery_v: float | None = None
    box_temperature_c: float | None = None
    camera_temperature_c: float | None = None
    humidity_pct: float | None = None
    signal_csq: int | None = None
    clock_offset_s: float | None = None


class TelemetryPage(BaseModel):
    """Telemetry of one station, newest first."""

    station_id: str
    items: list[TelemetryOut]


class AlertOut(BaseModel):
    """An alert key and its state."""

    key: str
    rule: str
    subject: str
    group: str
    active: bool
    level: str | None = None
    value: float | None = None
    message: str
    first_seen_at: datetime | None = None
    notified_at: datetime | None = None
    resolved_at: datetime | None = None


class NotificationOut(BaseModel):
    """A message of the outbox."""

    id: int
    group: str
    kind: str
    subject: str
    created_at: datetime
    sent_at: datetime | None = None
    attempts: int
    last_error: str | None = None


class AlertsOut(BaseModel):
    """Alerts and recent notifications."""

    alerts: list[AlertOut]
    notifications: list[NotificationOut]


class IngestHealthOut(BaseModel):
    """The last ingest pass: when it ran and the inputs it could not handle (left in the inbox, retried)."""

    pass_at_utc: str | None = None
    problem_count: int = 0
    problems: list[dict[str, str]] = []


class HealthOut(BaseModel):
    """Liveness and a few signs of life; status 'degraded' while ingest has problems."""

    status: str
    database: str
    queue: dict[str, int]
    last_capture_at: datetime | None = None
    reference_epoch_id: int | None = None  # the first good epoch unless an operator promoted another
    ingest: IngestHealthOut | None = None


class QuarantinedOut(BaseModel):
    """An input refused by ingest."""

    id: int
    station_folder: str
    files: str
    code: str
    reason: str
    path: str
    at_utc: datetime


class ReferenceOut(BaseModel):
    """Result of promoting a reference epoch."""

    reference_epoch_id: int
    requeued: list[int]


class QueuedOut(BaseModel):
    """Result of requeueing an epoch."""

    epoch_id: int
    state: str


StationOut.model_rebuild()
