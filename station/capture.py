"""One capture end to end: rules, spool admission, shot with escalation, sha256, sidecar, durable commit."""

from __future__ import annotations

import collections
import hashlib
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from shared import __version__
from shared.config.station import RulesSection
from shared.log import get_logger
from shared.wire import CaptureSidecar, ClockState, ImageFile, SensorReadings, format_utc, make_capture_id
from station.estimate import estimate_shot_bytes
from station.hardware.camera.supervisor import DISK_FULL, CaptureSupervisor
from station.spool import Spool, is_disk_full

SPOOL_WRITE_RETRY_S = 3600.0  # after a full-disk failure, try again at least this often even with no room back

log = get_logger("station.capture")


def skip_reason(readings: SensorReadings, rules: RulesSection) -> str | None:
    """Pure rule: why a capture must be skipped (battery, temperature window), or None. Unknown = go."""
    if rules.min_battery_v is not None and readings.battery_v is not None \
            and readings.battery_v < rules.min_battery_v:
        return "battery_low"
    temp = readings.box_temperature_c
    if temp is not None and rules.min_temperature_c is not None and temp < rules.min_temperature_c:
        return "temperature_below_window"
    if temp is not None and rules.max_temperature_c is not None and temp > rules.max_temperature_c:
        return "temperature_above_window"
    return None


@dataclass
class CaptureOutcome:
    """What happened to one scheduled or requested capture."""

    result: str  # "stored" | "skipped" | "failed"
    reason: str | None = None
    capture_id: str | None = None
    at_utc: str = field(default_factory=lambda: format_utc(datetime.now(UTC)))
    steps: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready fields for status and telemetry."""
        return {"result": self.result, "reason": self.reason, "capture_id": self.capture_id, "at_utc": self.at_utc,
                "steps": self.steps}


class Capturer:
    """Takes captures into the spool."""

    def __init__(self, station_id: str, supervisor: CaptureSupervisor, spool: Spool, rules: RulesSection,
                 configured_bytes: int = 30_000_000) -> None:
        """`configured_bytes`: the first-shot size estimate from the camera's quality (station/estimate.py)."""
        self.station_id = station_id
        self.supervisor = supervisor
        self.spool = spool
        self.rules = rules
        self.configured_bytes = configured_bytes
        self.recent_sizes: collections.deque[int] = collections.deque(
            (q.byte_size for q in spool.captures()[-5:]), maxlen=5)
        self.sequence = 0
        self.spool_write_fault: dict[str, Any] | None = None  # the last full-disk failure, until a shot is stored
        self._fault_free_bytes = 0
        self._fault_monotonic = 0.0

    @property
    def expected_bytes(self) -> int:
        """Bytes the next picture is expected to need (largest recent shot + margin, else configured)."""
        return estimate_shot_bytes(self.recent_sizes, self.configured_bytes)

    def _disk_full(self) -> bool:
        free = self.spool.free_bytes()
        return free is not None and free < self.expected_bytes

    def _throttled(self) -> bool:
        """After a full-disk failure, skip slots until room came back (or SPOOL_WRITE_RETRY_S passed)."""
        if self.spool_write_fault is None:
            return False
        free = self.spool.free_bytes() or 0
        if free >= self._fault_free_bytes + self.expected_bytes:
            return False
        return time.monotonic() - self._fault_monotonic < SPOOL_WRITE_RETRY_S

    def _spool_write_failed(self, capture_id: str, error: str, steps: list[str]) -> CaptureOutcome:
        free = self.spool.free_bytes()
        free_text = "unknown" if free is None else f"{free / 1e6:.1f} MB"
        reason = f"spool_write: {error} ({free_text} free on the spool volume {self.spool.root})"
        self.spool_write_fault = {"at_utc": format_utc(datetime.now(UTC)), "error": reason, "free_bytes": free}
        self._fault_free_bytes = free or 0
        self._fault_monotonic = time.monotonic()
        log.error("capture_not_stored", capture_id=capture_id, error=reason, camera="not reset (healthy)")
        return CaptureOutcome("failed", reason, capture_id, steps=steps)

    def capture(self, slot_utc: datetime, sensors: SensorReadings, clock: ClockState,
                honour_rules: bool = True) -> CaptureOutcome:
        """Check the rules and the spool, shoot, and commit picture then sidecar; never raises for faults."""
        if honour_rules:
            reason = skip_reason(sensors, self.rules)
            if reason:
                log.warning("capture_skipped", reason=reason, battery_v=sensors.battery_v,
                            box_temperature_c=sensors.box_temperature_c)
                return CaptureOutcome("skipped", reason)
        if self._throttled():
            log.warning("capture_skipped", reason="spool_write_throttled")
            return CaptureOutcome("skipped", "spool_write_throttled")
        admission = self.spool.admit(slot_utc, self.expected_bytes)
        if not admission.capture:
            log.warning("capture_skipped", reason=admission.reason)
            return CaptureOutcome("skipped", admission.reason)
        camera_id = self.supervisor.camera.camera_id
        captured_at = datetime.now(UTC)
        monotonic = time.monotonic()
        capture_id = make_capture_id(self.station_id, camera_id, captured_at, self.sequence % 10000)
        self.sequence += 1
        temp = self.spool.temp_path(f"{capture_id}.img")
        try:
            report = self.supervisor.shoot(temp, disk_full=self._disk_full)
            if not report.ok or report.info is None:
                self.spool.discard_temp(temp)
                if report.last_fault == DISK_FULL:
                    return self._spool_write_failed(capture_id, "No space left on device", report.steps)
                return CaptureOutcome("failed", report.last_fault, capture_id, steps=report.steps)
            info = report.info
            digest, size = _hash(temp)
            file_name = f"{capture_id}.{info.extension}"
            sidecar = CaptureSidecar(
                station_id=self.station_id, camera_id=camera_id, capture_id=capture_id,
                captured_at_utc=captured_at, monotonic_s=monotonic, clock=clock, exposure=info.exposure,
                image=ImageFile(file_name=file_name, byte_size=size, sha256=digest, width_px=info.width_px,
                                height_px=info.height_px, media_type=info.media_type),
                sensors=sensors, software_version=__version__,
            )
            self.spool.commit(temp, sidecar)
            self.recent_sizes.append(size)
            self.spool_write_fault = None
        except OSError as exc:  # ENOSPC and friends: nothing half-written stays under a final name
            self.spool.discard_temp(temp)
            if is_disk_full(exc):
                return self._spool_write_failed(capture_id, exc.strerror or str(exc), [])
            log.error("capture_not_stored", capture_id=capture_id, error=str(exc))
            return CaptureOutcome("failed", f"spool_write: {exc.strerror or exc}", capture_id)
        return CaptureOutcome("stored", None, capture_id, steps=report.steps)


def _hash(path: Any) -> tuple[str, int]:
    digest = hashlib.sha256()
    size = 0
    with open(path, "rb") as handle:
        while chunk := handle.read(1 << 20):
            digest.update(chunk)
            size += len(chunk)
    return digest.hexdigest(), size
