"""Capture: skip rules (table), sidecar contents, ENOSPC while storing."""

from __future__ import annotations

import errno
import os
from datetime import UTC, datetime
from pathlib import Path

import pytest

from shared.config.station import FakeCamera as FakeCameraConfig
from shared.config.station import RulesSection, SpoolSection
from shared.fsutil import sha256_file
from shared.wire import ClockState, SensorReadings
from station.capture import Capturer, skip_reason
from station.hardware.camera.fake import FakeCamera
from station.hardware.camera.supervisor import CaptureSupervisor
from station.spool import Spool

SLOT = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)


@pytest.mark.parametrize(("battery", "temp", "expected"), [
    (12.5, 10.0, None), (11.0, 10.0, "battery_low"), (None, 10.0, None),
    (12.5, -20.0, "temperature_below_window"), (12.5, 40.0, "temperature_above_window"), (12.5, None, None),
])
def test_skip_rules(battery: float | None, temp: float | None, expected: str | None) -> None:
    rules = RulesSection(min_battery_v=11.5, min_temperature_c=-15.0, max_temperature_c=35.0)
    assert skip_reason(SensorReadings(battery_v=battery, box_temperature_c=temp), rules) == expected


def capturer(tmp_path: Path) -> Capturer:
    camera = FakeCamera(FakeCameraConfig(type="fake", image_bytes=3000), in_process=True)
    return Capturer("left", CaptureSupervisor(camera, 0, 0.0), Spool(tmp_path, SpoolSection()), RulesSection())


def test_capture_writes_a_sidecar_with_clock_sensors_and_hash(tmp_path: Path) -> None:
    cap = capturer(tmp_path)
    sensors = SensorReadings(battery_v=12.4, box_temperature_c=3.0)
    outcome = cap.capture(SLOT, sensors, ClockState(offset_s=-0.02, synced=True, source="ntp"))
    assert outcome.result == "stored"
    (queued,) = cap.spool.captures()
    assert queued.capture_id == outcome.capture_id and sha256_file(queued.image_path) == queued.sha256
    text = queued.sidecar_path.read_text()
    assert '"offset_s": -0.02' in text and '"battery_v": 12.4' in text


def test_disk_full_while_storing_is_reported_and_leaves_no_file(tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    cap = capturer(tmp_path)

    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    outcome = cap.capture(SLOT, SensorReadings(), ClockState(offset_s=0.0, synced=False))
    monkeypatch.undo()
    assert outcome.result == "failed" and (outcome.reason or "").startswith("spool_write: No space left on device")
    assert list((tmp_path / "queue").iterdir()) == []
    # throttled until room comes back (the simulated failure left the disk as roomy as before)
    assert cap.capture(SLOT, SensorReadings(), ClockState(offset_s=0.0, synced=False)).reason == \
        "spool_write_throttled"
