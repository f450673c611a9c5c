"""Disk full while the camera writes the picture (a real full tmpfs): `spool_write`, throttled, camera untouched."""

from __future__ import annotations

from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from shared.config.station import FakeCamera as FakeCameraConfig
from shared.config.station import RulesSection, SpoolSection
from shared.wire import ClockState, SensorReadings, TelemetryDocument
from station.capture import Capturer
from station.hardware.camera.base import CameraFault
from station.hardware.camera.fake import FakeCamera
from station.hardware.camera.supervisor import CaptureSupervisor, plan_next
from station.spool import Spool
from tests.station.helpers import fill_volume

SLOT = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)
CLOCK = ClockState(offset_s=0.0, synced=True)


def test_plan_for_a_full_disk_is_never_a_reset() -> None:
    assert plan_next("disk_full", 2, False, False) == "spool_write"
    assert plan_next("disk_full", 0, True, True) == "spool_write"


def test_full_disk_during_the_shot_is_spool_write_and_throttles(small_volume: Callable[[int], Path]) -> None:
    volume = small_volume(3_000_000)
    camera = FakeCamera(FakeCameraConfig(type="fake", image_bytes=1_200_000, capture_timeout_s=30))
    supervisor = CaptureSupervisor(camera, 2, 0.0)
    # the estimate is too small (a body set to RAW+JPEG by hand): admission lets the shot through
    cap = Capturer("left", supervisor, Spool(volume, SpoolSection(min_free_bytes=0)), RulesSection(),
                   configured_bytes=100_000)
    filler = fill_volume(volume, leave_bytes=400_000)
    outcome = cap.capture(SLOT, SensorReadings(), CLOCK)
    assert outcome.result == "failed" and outcome.reason is not None
    assert outcome.reason.startswith("spool_write: ") and str(volume) in outcome.reason and "MB free" in outcome.reason
    assert outcome.steps == ["shot"] and camera.resets == [] and camera.shots == 1 and not supervisor.lost
    assert [p.name for p in (volume / "queue").iterdir()] == []  # no half picture left behind
    assert cap.spool_write_fault is not None and cap.spool_write_fault["error"] == outcome.reason
    doc = TelemetryDocument.model_validate({
        "station_id": "left", "updated_at_utc": "2026-05-01T12:00:00Z", "sensors": {}, "clock": {"synced": True},
        "queue": {"count": 0, "bytes": 0, "free_bytes": 0, "fraction": 0.0}, "spool_write": cap.spool_write_fault})
    assert doc.spool_write is not None and doc.spool_write.error == outcome.reason
    # throttled: the next slots do not shoot until room comes back
    assert cap.capture(SLOT, SensorReadings(), CLOCK).reason == "spool_write_throttled" and camera.shots == 1
    filler.unlink()
    again = cap.capture(SLOT, SensorReadings(), CLOCK)
    assert again.result == "stored" and cap.spool_write_fault is None and camera.resets == []


class _GenericWriteError(FakeCamera):
    """A camera library that reports a failed file write as a generic error (libgphoto2's GP_ERROR -1)."""

    def capture(self, out_path: Path) -> Any:
        self.shots += 1
        raise CameraFault("unknown", "Unspecified error", -1)


def test_a_generic_fault_on_a_full_spool_is_taken_as_disk_full() -> None:
    camera = _GenericWriteError(FakeCameraConfig(type="fake"), in_process=True)
    supervisor = CaptureSupervisor(camera, 2, 0.0)
    report = supervisor.shoot(Path("/nonexistent/x.img"), disk_full=lambda: True)
    assert report.faults == ["disk_full"] and camera.shots == 1 and camera.resets == [] and not supervisor.lost
    healthy_disk = supervisor.shoot(Path("/nonexistent/x.img"), disk_full=lambda: False)
    assert "usb_reset" in healthy_disk.steps and supervisor.lost  # a real camera fault still escalates


def test_the_first_spool_write_failure_sends_telemetry_at_once(tmp_path: Path) -> None:
    from station.capture import CaptureOutcome
    from station.daemon import Daemon, telemetry_document
    from tests.station.helpers import write_config

    daemon = Daemon(write_config(tmp_path))
    calls = []

    def full(*args: object, **kwargs: object) -> CaptureOutcome:
        daemon.capturer.spool_write_fault = {"at_utc": "2026-05-01T12:00:00Z", "error": "spool_write: full",
                                             "free_bytes": 0}
        calls.append(1)
        return CaptureOutcome("failed", "spool_write: full")

    daemon.capturer.capture = full  # type: ignore[method-assign]
    daemon.capture_job()
    assert daemon.scheduler.get_job("telemetry-now") is not None
    doc = telemetry_document(daemon.status())
    assert doc.spool_write is not None and doc.spool_write.error == "spool_write: full"
    daemon.scheduler.remove_job("telemetry-now")
    daemon.capture_job()  # still failing: no second immediate document
    assert daemon.scheduler.get_job("telemetry-now") is None and len(calls) == 2
