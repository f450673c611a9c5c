"""station.toml: what one camera box does (camera, spool, upload, schedule, sensors, modem, clock, rules)."""

from __future__ import annotations

import re
from datetime import datetime
from typing import Literal

from pydantic import Field, field_validator, model_validator

from shared.config.loader import ConfigModel
from shared.wire import ID_PATTERN

DEFAULT_STATION_CONFIG = "/etc/slopewatch/station.toml"

_WINDOW = re.compile(r"^([01]\d|2[0-3]):([0-5]\d)-([01]\d|2[0-4]):([0-5]\d)$")


class Gphoto2Camera(ConfigModel):
    """A real DSLR over USB driven by libgphoto2."""

    type: Literal["gphoto2"]
    camera_id: str = Field(default="cam", pattern=ID_PATTERN)
    iso: int = Field(default=100, gt=0)
    aperture_f: float = Field(default=8.0, gt=0.0)
    shutter_s: float | None = Field(default=None, gt=0.0, description="None lets the camera choose")
    capture_timeout_s: float = Field(default=60.0, gt=0.0)
    image_format: str = Field(default="Large Fine JPEG", description="gphoto2 'imageformat' choice label")
    image_quality: str | None = Field(
        default=None, description="gphoto2 'imagequality' (or 'jpegquality') choice label, e.g. 'Fine'; None keeps "
        "the camera's; on bodies with no 'imageformat' (Nikon) image_format goes to 'imagequality' instead")
    focal_length_mm: float = Field(default=50.0, gt=0.0, description="lens focal length written in sidecars")
    port: str | None = Field(default=None, description="gphoto2 port, e.g. usb:001,004; None = first camera")
    model: str | None = Field(default=None, description="gphoto2 model name (with port: skips autodetection)")
    retries: int = Field(default=2, ge=0, le=10, description="plain retries before a USB reset")
    retry_delay_s: float = Field(default=5.0, ge=0.0)
    usb_reset_command: list[str] | None = Field(
        default=None, description="argv that resets the camera's USB port (e.g. usbreset 04a9:3147)")
    power_cycle_command: list[str] | None = Field(
        default=None, description="argv that power-cycles the camera (relay/GPIO hook)")
    power_cycle_wait_s: float = Field(default=20.0, ge=0.0, description="wait after a power cycle, seconds")


class TwinCamera(ConfigModel):
    """A simulated camera that renders pictures from the digital twin."""

    type: Literal["twin"]
    camera_id: str = Field(default="cam", pattern=ID_PATTERN)
    twin_dir: str = Field(description="folder written by `slopewatch twin render`")
    camera: str = Field(description="camera key in the twin's site.toml (e.g. left)")
    capture_timeout_s: float = Field(default=120.0, gt=0.0)
    epoch_every_s: float | None = Field(
        default=None, gt=0.0,
        description="demo clock: render epoch floor(unix_time / this) mod the twin's epochs (same on both "
                    "boxes for the same slot); None = the twin's own schedule for the capture time")
    epoch_zero_utc: datetime | None = Field(
        default=None,
        description="demo clock: with epoch_every_s, the slot starting at this UTC time renders epoch 0 and "
                    "later slots count up to the twin's last epoch (then stay there)")


class FakeCamera(ConfigModel):
    """A fault-injecting fake camera producing deterministic pseudo-JPEG bytes (tests, benches, bring-up)."""

    type: Literal["fake"]
    camera_id: str = Field(default="cam", pattern=ID_PATTERN)
    width_px: int = Field(default=640, gt=0)
    height_px: int = Field(default=480, gt=0)
    image_bytes: int = Field(default=200_000, ge=64, description="size of each fake picture, bytes")
    seed: int = 0
    faults: list[Literal["ok", "hang", "busy", "io", "usb", "not_found"]] = Field(
        default_factory=list, description="scripted outcomes for successive shots, then 'ok' forever")
    hang_s: float = Field(default=3600.0, gt=0.0, description="how long a 'hang' lasts, seconds")
    capture_timeout_s: float = Field(default=10.0, gt=0.0)
    retries: int = Field(default=2, ge=0, le=10)
    retry_delay_s: float = Field(default=0.0, ge=0.0)


class SftpTransportConfig(ConfigModel):
    """Upload over SFTP (paramiko): key auth, host key pinned in a known_hosts file."""

    type: Literal["sftp"]
    host: str
    port: int = Field(default=22, gt=0, lt=65536)
    username: str
    key_file: str = Field(description="private key file (ed25519 or RSA)")
    known_hosts_file: str = Field(description="known_hosts holding the server's pinned host key")
    remote_dir: str = Field(default=".", description="inbox folder on the server (relative to the chroot)")
    timeout_s: float = Field(default=30.0, gt=0.0)


class FolderTransportConfig(ConfigModel):
    """Upload into a local folder (the demo without sshd; a mounted share)."""

    type: Literal["folder"]
    path: str


class UploadSection(ConfigModel):
    """When and how fast pictures leave the box."""

    transport: SftpTransportConfig | FolderTransportConfig | None = Field(default=None, discriminator="type")
    windows_utc: list[str] = Field(
        default_factory=list, description="'HH:MM-HH:MM' UTC upload windows; empty = always")
    bandwidth_limit_bytes_s: int | None = Field(default=None, gt=0, description="cap on upload rate")
    chunk_bytes: int = Field(default=32768, ge=1024, le=1 << 20)
    poll_interval_s: float = Field(default=5.0, gt=0.0, description="pause between upload rounds")
    receipt_wait_s: float = Field(default=600.0, gt=0.0,
                                  description="re-send a capture whose receipt has not come after this")
    backoff_initial_s: float = Field(default=5.0, gt=0.0)
    backoff_max_s: float = Field(default=900.0, gt=0.0)

    @field_validator("windows_utc")
    @classmethod
    def _check_windows(cls, value: list[str]) -> list[str]:
        for window in value:
            match = _WINDOW.match(window)
            if not match:
                raise ValueError(f"window {window!r} is not 'HH:MM-HH:MM' (UTC)")
            start_h, start_m, end_h, end_m = (int(g) for g in match.groups())
            if end_h == 24 and end_m:
                raise ValueError(f"window {window!r} ends after 24:00")
            if (start_h, start_m) == (end_h % 24, end_m):
                raise ValueError(f"window {window!r} is empty (starts where it ends); leave windows_utc empty "
                                 "to upload at any time")
        return value


class SpoolSection(ConfigModel):
    """Limits of the local picture store."""

    quota_bytes: int = Field(default=8 * 1024**3, gt=0, description="most bytes the queue may hold")
    min_free_bytes: int = Field(default=512 * 1024**2, ge=0, description="free-disk floor kept on the volume")
    high_water_fraction: float = Field(default=0.8, gt=0.0, le=1.0,
                                       description="above this share of the quota the capture rate is lowered")
    reduced_rate_divisor: int = Field(default=4, ge=1, description="when high, keep one slot in this many")
    eviction: Literal["never", "oldest_non_reference"] = Field(
        default="never", description="what to do when full: stop capturing, or evict (see deploy/station)")
    reference_hours_utc: list[int] = Field(
        default_factory=lambda: [12], description="captures in these UTC hours are never evicted")


class ScheduleSection(ConfigModel):
    """Capture instants (identical on both boxes) and housekeeping intervals."""

    capture_cron: str = Field(default="0 8-16/2 * * *",
                              description="crontab (UTC): minute hour dom month dow; 6 fields = seconds first")
    misfire_grace_s: int = Field(default=300, gt=0)
    telemetry_interval_min: float = Field(default=15.0, gt=0.0)
    clock_check_interval_min: float = Field(default=15.0, gt=0.0)


class ClockSection(ConfigModel):
    """SNTP clock check."""

    enabled: bool = Field(default=True, description="false disables the SNTP check (sidecars say synced=false)")
    sntp_server: str = Field(default="pool.ntp.org", min_length=1)
    sntp_port: int = Field(default=123, gt=0, lt=65536)
    timeout_s: float = Field(default=5.0, gt=0.0)
    tolerance_s: float = Field(default=0.5, gt=0.0, description="|offset| above this means not synced")


class SerialDevice(ConfigModel):
    """A device on a serial line."""

    type: Literal["serial", "fake", "none"] = "none"
    port: str | None = Field(default=None, description="e.g. /dev/ttyUSB0")
    baud: int = Field(default=115200, gt=0)
    timeout_s: float = Field(default=2.0, gt=0.0)


class ModemSection(SerialDevice):
    """The GSM modem and the data link it carries."""

    link_up_command: list[str] | None = Field(default=None, description="argv, e.g. ['pon', 'gsm']")
    link_down_command: list[str] | None = Field(default=None, description="argv, e.g. ['poff', 'gsm']")
    link_check_command: list[str] | None = Field(default=None,
                                                 description="argv exiting 0 when the link is up")
    backoff_initial_s: float = Field(default=10.0, gt=0.0)
    backoff_max_s: float = Field(default=1800.0, gt=0.0)


class RulesSection(ConfigModel):
    """When a scheduled capture is skipped."""

    min_battery_v: float | None = Field(default=11.5, description="skip below this battery voltage")
    min_temperature_c: float | None = Field(default=None, description="skip below this box temperature")
    max_temperature_c: float | None = Field(default=None, description="skip above this box temperature")

    @model_validator(mode="after")
    def _range(self) -> RulesSection:
        low, high = self.min_temperature_c, self.max_temperature_c
        if low is not None and high is not None and low >= high:
            raise ValueError(f"min_temperature_c {low:g} is not below max_temperature_c {high:g}: every capture "
                             "would be skipped")
        return self


class StationConfig(ConfigModel):
    """The whole station.toml."""

    station_id: str = Field(pattern=ID_PATTERN)
    camera: Gphoto2Camera | TwinCamera | FakeCamera = Field(discriminator="type")
    spool_dir: str = Field(default="/var/spool/slopewatch")
    state_dir: str = Field(default="/var/lib/slopewatch", description="status, pid and daemon log")
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    spool: SpoolSection = Field(default_factory=SpoolSection)
    upload: UploadSection = Field(default_factory=UploadSection)
    schedule: ScheduleSection = Field(default_factory=ScheduleSection)
    clock: ClockSection = Field(default_factory=ClockSection)
    sensors: SerialDevice = Field(default_factory=SerialDevice)
    modem: ModemSection = Field(default_factory=ModemSection)
    rules: RulesSection = Field(default_factory=RulesSection)
