"""Small builders for station tests."""

from __future__ import annotations

import os
from datetime import UTC, datetime, timedelta

from shared.wire import CaptureSidecar, ClockState, Exposure, ImageFile, SensorReadings, make_capture_id
from station.spool import QueuedCapture, Spool

BASE = datetime(2026, 5, 1, 8, 0, tzinfo=UTC)


def store_fake_capture(spool: Spool, size: int = 5000, index: int = 0, when: datetime | None = None,
                       station_id: str = "left") -> QueuedCapture:
    """Put one random picture with a valid sidecar into the spool through the real commit path."""
    import hashlib

    when = when or BASE + timedelta(minutes=index)
    capture_id = make_capture_id(station_id, "cam", when, index % 10000)
    data = os.urandom(size)
    temp = spool.temp_path(f"{capture_id}.img")
    temp.write_bytes(data)
    sidecar = CaptureSidecar(
        station_id=station_id, camera_id="cam", capture_id=capture_id, captured_at_utc=when, monotonic_s=1.0,
        clock=ClockState(offset_s=0.0, synced=True), exposure=Exposure(iso=100, aperture_f=8.0, shutter_s=0.01,
                                                                       focal_length_mm=50.0),
        image=ImageFile(file_name=f"{capture_id}.jpg", byte_size=size, sha256=hashlib.sha256(data).hexdigest(),
                        width_px=10, height_px=10),
        sensors=SensorReadings(), software_version="test",
    )
    return spool.commit(temp, sidecar)
