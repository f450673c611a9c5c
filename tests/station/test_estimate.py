"""The spool admits a shot by its expected size: the camera's configured quality first, then past shots."""

from __future__ import annotations

import json
import subprocess
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

import pytest

from shared.config.station import FakeCamera as FakeCameraConfig
from shared.config.station import Gphoto2Camera, RulesSection, SpoolSection
from shared.wire import ClockState, SensorReadings
from station.capture import Capturer
from station.estimate import MARGIN, configured_shot_bytes, estimate_shot_bytes
from station.hardware.camera.fake import FakeCamera
from station.hardware.camera.supervisor import CaptureSupervisor
from station.spool import Spool
from tests.station.helpers import cli, write_config

SLOT = datetime(2026, 5, 1, 12, 0, tzinfo=UTC)


@pytest.mark.parametrize(("image_format", "low", "high"), [
    ("Large Fine JPEG", 8e6, 16e6), ("Small Normal JPEG", 1e6, 3e6), ("RAW", 20e6, 40e6),
    ("RAW + Large Fine JPEG", 35e6, 50e6),
])
def test_configured_quality_sets_the_first_estimate(image_format: str, low: float, high: float) -> None:
    size = configured_shot_bytes(Gphoto2Camera(type="gphoto2", image_format=image_format))
    assert low <= size <= high


def test_past_shots_win_over_the_configuration() -> None:
    assert estimate_shot_bytes([], 12_000_000) == 12_000_000
    assert estimate_shot_bytes([900_000, 1_000_000], 12_000_000) == int(1_000_000 * MARGIN)


def test_a_3_mb_spool_captures(tmp_path: Path) -> None:
    cam_cfg = FakeCameraConfig(type="fake", image_bytes=1_000_000)
    spool = Spool(tmp_path, SpoolSection(quota_bytes=3_000_000, min_free_bytes=0))
    cap = Capturer("left", CaptureSupervisor(FakeCamera(cam_cfg, in_process=True), 0, 0.0), spool, RulesSection(),
                   configured_shot_bytes(cam_cfg))
    results = [cap.capture(SLOT, SensorReadings(), ClockState(offset_s=0.0, synced=True)) for _ in range(3)]
    assert [r.result for r in results[:2]] == ["stored", "stored"]
    assert (results[2].result, results[2].reason) == ("skipped", "spool_full")  # 2 MB + 1.1 MB > 3 MB
    reopened = Capturer("left", cap.supervisor, spool, RulesSection(), 30_000_000)
    assert reopened.expected_bytes == int(1_000_000 * MARGIN)  # a restart estimates from the queue


def test_the_daemon_with_a_3_mb_spool_captures(tmp_path: Path,
                                               start_daemon: Callable[..., subprocess.Popen[bytes]]) -> None:
    config = write_config(tmp_path, camera={"type": "fake", "image_bytes": 1_000_000},
                          spool={"quota_bytes": 3_000_000, "min_free_bytes": 0})
    start_daemon(config)
    assert json.loads(cli(config, "capture-now", "--wait-s", "30").stdout)["result"] == "stored"
