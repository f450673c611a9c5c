"""server.toml: the control-centre server: folders, database, ingest, pairing, processing, alerts, API."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from shared.config.loader import ConfigModel
from shared.wire import ID_PATTERN

SERVER_FORMAT_VERSION = 1

AlertLevel = Literal["attention", "alert", "alarm"]
CloudFormat = Literal["ply", "las", "txt"]
DEFAULT_CLOUD_FORMATS: tuple[CloudFormat, ...] = ("ply", "las")  # server/epoch/surface_folder.py's default too


class IngestSection(ConfigModel):
    """How the inbox watcher takes pictures from the stations' SFTP folders."""

    inbox_dir: str | None = Field(
        default=None, description="folder holding one sub-folder per station; default DATA_DIR/inbox"
    )
    station_subdir: str = Field(
        default="", pattern=r"^([A-Za-z0-9_-]+)?$",
        description="writable folder inside each station's (root-owned) SFTP chroot, e.g. 'inbox'; '' for none",
    )
    poll_interval_s: float = Field(default=2.0, gt=0.0, description="seconds between inbox scans")
    max_image_bytes: int = Field(default=80_000_000, gt=0, description="pictures larger than this are refused")
    max_sidecar_bytes: int = Field(default=65_536, gt=0, description="sidecars larger than this are refused")
    clock_tolerance_s: float = Field(
        default=1.0, gt=0.0, description="largest accepted |station clock offset|, seconds"
    )
    require_clock_synced: bool = Field(default=True, description="refuse pictures whose clock was not synced")
    stale_part_s: float = Field(
        default=86_400.0, gt=0.0, description="a .part older than this is quarantined as abandoned, seconds"
    )


class PairingSection(ConfigModel):
    """How left and right captures are joined into one epoch."""

    tolerance_s: float = Field(default=2.0, gt=0.0, description="largest time difference inside a pair, s")
    timeout_s: float = Field(
        default=600.0, gt=0.0, description="a capture without a partner after this long is an incomplete epoch, s"
    )
    left_camera: str = Field(default="left", description="key of the left camera in site.toml [cameras]")
    right_camera: str = Field(default="right", description="key of the right camera in site.toml [cameras]")


# the measuring chain a fresh install runs (server/processing/stages.py BUILTIN_STAGES); series values and
# alert rules follow from the change stage's output without a stage of their own
DEFAULT_STAGES = ("verify", "stabilise", "surface", "change")


BROKER_SCHEMES = ("amqp", "amqps", "pyamqp")


def _shown(url: str) -> str:
    """A broker URL with its password hidden."""
    head, sep, rest = url.partition("://")
    creds, at, host = rest.rpartition("@")
    if not at or ":" not in creds:
        return url
    return f"{head}{sep}{creds.partition(':')[0]}:***@{host}"


class ProcessingSection(ConfigModel):
    """The durable epoch queue and its worker processes."""

    executor: Literal["local", "celery"] = Field(
        default="local",
        description="who runs the jobs: 'local' worker processes of `serve` (nothing else to install or run) or "
                    "'celery' workers (`slopewatch server worker`) on any host, over the broker at broker_url",
    )
    broker_url: str | None = Field(
        default=None, description="executor = 'celery': the RabbitMQ broker, amqp://user:password@host:5672//"
    )
    broker_queue: str = Field(
        default="slopewatch.jobs", pattern=r"^[A-Za-z0-9._-]{1,200}$",
        description="executor = 'celery': the broker queue of this installation (distinct per installation "
                    "sharing a broker)",
    )
    stages: list[str] = Field(
        default_factory=lambda: list(DEFAULT_STAGES),
        description="stage names in order: built-in (verify, stabilise, surface, change), registered by a "
                    "plugin module, or 'package.module:function'",
    )
    plugin_modules: list[str] = Field(
        default_factory=list, description="modules imported by every worker so that they can register stages"
    )
    workers: int = Field(default=1, ge=0, le=64, description="worker processes started by `serve`")
    max_attempts: int = Field(default=3, ge=1, description="attempts per epoch before it is marked failed")
    backoff_s: float = Field(default=30.0, ge=0.0, description="first retry delay; doubles per attempt, s")
    lease_s: float = Field(
        default=1800.0, gt=0.0, description="a running job whose worker went silent this long is retaken, s"
    )
    heartbeat_s: float = Field(
        default=10.0, gt=0.0, description="a worker renews its job's lease and its own heartbeat this often, s"
    )
    worker_timeout_s: float = Field(
        default=60.0, gt=0.0,
        description="a worker whose heartbeat is older than this is dead: its running job is retaken at once, s",
    )
    stage_timeout_s: float = Field(default=3600.0, gt=0.0, description="longest one stage may run, s")
    poll_interval_s: float = Field(default=1.0, gt=0.0, description="idle worker's wait between queue checks")
    process_incomplete: bool = Field(default=False, description="queue incomplete epochs too")
    point_spacing_px: int = Field(
        default=1, ge=1, le=64,
        description="surface stage: a point at every N-th rectified pixel; 2 quarters the point clouds "
                    "(at 21 MP, 1 writes ~530 MB of LAS and PLY an epoch, ~200 MB more with TXT)",
    )
    point_cloud_formats: list[CloudFormat] = Field(
        default_factory=lambda: list(DEFAULT_CLOUD_FORMATS), min_length=1,
        description="surface stage: point cloud files per epoch (the text cloud, 6 M lines at 21 MP, is opt-in)",
    )

    @model_validator(mode="after")
    def _executor_and_broker(self) -> ProcessingSection:
        if self.executor == "celery":
            if not self.broker_url:
                raise ValueError("executor = 'celery' needs broker_url (e.g. amqp://guest:guest@127.0.0.1:5672//)")
            scheme = self.broker_url.partition("://")[0]
            if "://" not in self.broker_url or scheme not in BROKER_SCHEMES:
                raise ValueError(f"broker_url {_shown(self.broker_url)!r}: expected a RabbitMQ URL "
                                 f"({' or '.join(s + '://' for s in BROKER_SCHEMES)}host:5672//)")
        elif self.broker_url is not None:
            raise ValueError("broker_url is set but executor = 'local' does not use a broker; set executor = "
                             "'celery' or remove broker_url")
        return self

    @model_validator(mode="after")
    def _heartbeat_within_lease(self) -> ProcessingSection:
        for key in ("lease_s", "worker_timeout_s"):
            if self.heartbeat_s >= getattr(self, key):
                raise ValueError(f"heartbeat_s ({self.heartbeat_s:g}) must be shorter than {key} "
                                 f"({getattr(self, key):g}): a live worker would lose its job")
        return self


class ThresholdRule(ConfigModel):
    """A displacement, velocity or acceleration threshold at one virtual point or over one zone."""

    name: str = Field(pattern=ID_PATTERN)
    quantity: Literal["displacement", "velocity", "acceleration"]
    point: str | None = Field(default=None, description="virtual point id (site.toml)")
    zone: str | None = Field(default=None, description="zone name: every virtual point of that zone")
    attention: float | None = Field(default=None, gt=0.0, description="m, m/day or m/day^2 by quantity")
    alert: float | None = Field(default=None, gt=0.0, description="m, m/day or m/day^2 by quantity")
    alarm: float | None = Field(default=None, gt=0.0, description="m, m/day or m/day^2 by quantity")
    confirm_epochs: int = Field(default=2, ge=1, description="consecutive epochs over a level before it counts")
    min_sigmas: float = Field(default=0.0, ge=0.0, le=10.0,
                              description="velocity/acceleration: a level counts only when |value| minus this many "
                                          "1-sigma errors reaches it (0: the estimate itself)")

    @model_validator(mode="after")
    def _where_and_levels(self) -> ThresholdRule:
        if (self.point is None) == (self.zone is None):
            raise ValueError(f"rule '{self.name}': give exactly one of point or zone")
        levels = [v for v in (self.attention, self.alert, self.alarm) if v is not None]
        if not levels:
            raise ValueError(f"rule '{self.name}': give at least one of attention, alert, alarm")
        if levels != sorted(levels):
            raise ValueError(f"rule '{self.name}': thresholds must rise from attention to alert to alarm")
        return self


class HealthSection(ConfigModel):
    """Station and processing health checks (each raises an 'attention' or 'alert' level)."""

    no_pictures_h: float = Field(default=6.0, gt=0.0, description="hours without a picture from a station")
    offline_h: float = Field(
        default=24.0, gt=0.0, description="hours without pictures or telemetry: station offline"
    )
    battery_low_v: float = Field(default=11.5, description="battery below this voltage, volts")
    temperature_min_c: float = Field(default=-30.0, description="box temperature below this, deg C")
    temperature_max_c: float = Field(default=60.0, description="box temperature above this, deg C")
    rotation_jump_deg: float = Field(
        default=0.05, gt=0.0, description="box rotation change between epochs above this, degrees"
    )
    min_inliers: int = Field(default=50, ge=0, description="stabilisation inliers below this: collapse")
    incomplete_epochs: int = Field(default=3, ge=1, description="this many incomplete epochs in a row")
    no_measurement_epochs: int = Field(
        default=3, ge=1, description="this many processed epochs in a row rejected or failed: no measurement"
    )
    level: AlertLevel = Field(default="attention", description="level of every health alert")

    @model_validator(mode="after")
    def _temperature_range(self) -> HealthSection:
        if self.temperature_min_c >= self.temperature_max_c:
            raise ValueError(f"temperature_min_c {self.temperature_min_c:g} is not below temperature_max_c "
                             f"{self.temperature_max_c:g}: the temperature alert would never clear")
        return self


class InhibitRule(ConfigModel):
    """While `source` is active for a subject, notifications of `target` for the same subject are muted."""

    source: str
    target: str


class SmtpSection(ConfigModel):
    """The outgoing mail server."""

    host: str = "127.0.0.1"
    port: int = Field(default=25, gt=0, lt=65536)
    starttls: bool = Field(default=False, description="upgrade the connection with STARTTLS")
    ssl: bool = Field(default=False, description="implicit TLS (SMTPS, usually port 465)")
    username: str | None = None
    password_file: str | None = Field(default=None, description="file holding the password (not the password)")
    ca_file: str | None = Field(default=None, description="CA bundle to verify the server's certificate")
    allow_plaintext_login: bool = Field(
        default=False, description="log in (send the password) without ssl or starttls; only on a trusted link")
    sender: str = "slopewatch@localhost"
    timeout_s: float = Field(default=20.0, gt=0.0)
    retry_s: float = Field(default=60.0, ge=0.0, description="first retry delay of an unsent message, s")


class AlertsSection(ConfigModel):
    """Alert rules, notification policy and recipients."""

    rules: list[ThresholdRule] = Field(default_factory=list)
    health: HealthSection = Field(default_factory=HealthSection)
    inhibit: list[InhibitRule] = Field(
        default_factory=lambda: [InhibitRule(source="station_offline", target="no_pictures")]
    )
    repeat_interval_s: float = Field(default=21_600.0, gt=0.0, description="repeat an open alert after, s")
    send_resolved: bool = True
    recipients: list[str] = Field(default_factory=list)
    smtp: SmtpSection = Field(default_factory=SmtpSection)
    evaluate_interval_s: float = Field(default=60.0, gt=0.0, description="station health check period, s")


class ApiSection(ConfigModel):
    """The REST API."""

    page_size_max: int = Field(default=500, ge=1)
    public_health: bool = Field(default=True, description="/health without a token")


class WebSection(ConfigModel):
    """The web pages for hazard managers and operators (sign-in with an API token, session cookie)."""

    session_max_age_s: float = Field(default=43_200.0, gt=0.0, description="a sign-in lasts this long, s")
    secure_cookie: bool = Field(
        default=False, description="mark the session cookie Secure (set it when the pages are served over HTTPS)"
    )
    session_key_file: str | None = Field(
        default=None, description="file holding the cookie signing key (default DATA_DIR/secrets/web_session.key, "
        "created on first use)"
    )
    stale_epoch_h: float = Field(default=12.0, gt=0.0, description="newest measured epoch older than this: stale, h")
    stale_upload_h: float = Field(default=6.0, gt=0.0, description="a station's newest picture older than this, h")
    stale_telemetry_h: float = Field(
        default=2.0, gt=0.0, description="a station's newest telemetry older than this: stale, h"
    )
    queue_backlog_max: int = Field(default=10, ge=0, description="more queued epochs than this: backlog warning")
    refresh_s: float = Field(default=15.0, ge=1.0, description="the pages refresh their status and tables every, s")


class ServerConfig(ConfigModel):
    """The whole server.toml."""

    format_version: int = Field(default=SERVER_FORMAT_VERSION, ge=1, le=SERVER_FORMAT_VERSION)
    data_dir: str = Field(default="/var/lib/slopewatch", description="archive, products and inboxes live here")
    database_url: str = Field(default="sqlite:////var/lib/slopewatch/slopewatch.db")
    site_file: str = Field(default="/etc/slopewatch/site.toml")
    listen_host: str = "127.0.0.1"
    listen_port: int = Field(default=8080, gt=0, lt=65536)
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    ingest: IngestSection = Field(default_factory=IngestSection)
    pairing: PairingSection = Field(default_factory=PairingSection)
    processing: ProcessingSection = Field(default_factory=ProcessingSection)
    alerts: AlertsSection = Field(default_factory=AlertsSection)
    api: ApiSection = Field(default_factory=ApiSection)
    web: WebSection = Field(default_factory=WebSection)
