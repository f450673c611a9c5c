"""deploy/station files: the example configuration validates, the unit names real commands."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from shared.config import load_config
from shared.config.station import Gphoto2Camera, SftpTransportConfig, StationConfig
from station.daemon import cron_trigger

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "station"


def test_example_station_toml_is_valid_and_complete() -> None:
    cfg = load_config(DEPLOY / "station.example.toml", StationConfig)
    assert isinstance(cfg.camera, Gphoto2Camera) and cfg.camera.power_cycle_command
    assert isinstance(cfg.upload.transport, SftpTransportConfig)
    assert cfg.sensors.type == "serial" and cfg.modem.link_up_command
    cron_trigger(cfg.schedule.capture_cron)


@pytest.mark.skipif(not Path("/bin/ip").exists() or shutil.which("unshare") is None, reason="needs iproute2, unshare")
def test_example_link_check_says_up_only_for_an_interface_that_is_up_with_an_address() -> None:
    from station.hardware.modem.base import NoModem
    from station.hardware.modem.serial import LinkManager

    check = load_config(DEPLOY / "station.example.toml", StationConfig).modem.link_check_command
    assert check is not None

    def up(device: str, prefix: tuple[str, ...] = ()) -> bool:
        argv = [*prefix, *(a.replace("ppp0", device) for a in check)]
        return LinkManager(NoModem(), None, None, argv, 1.0, 1.0).is_up()

    if subprocess.run(["unshare", "-n", "true"], capture_output=True).returncode != 0:
        pytest.skip("unshare -n not permitted here")
    # in a fresh network namespace lo exists but is down: a check that only asks "does it exist" says up
    assert up("lo") and not up("lo", ("unshare", "-n")) and not up("swnosuch0")


def test_demo_station_toml_is_valid() -> None:
    cfg = load_config(DEPLOY / "station.demo.toml", StationConfig)
    assert cfg.camera.type == "twin" and cfg.upload.transport is not None
    cron_trigger(cfg.schedule.capture_cron)


def test_unit_runs_the_daemon_in_the_foreground_with_notify() -> None:
    unit = (DEPLOY / "slopewatch-station.service").read_text()
    assert "Type=notify" in unit and "station run --config /etc/slopewatch/station.toml" in unit
    assert "ExecReload=/bin/kill -HUP $MAINPID" in unit and "WatchdogSec=" in unit
    tmpfiles = (DEPLOY / "tmpfiles-slopewatch.conf").read_text()
    assert "/var/spool/slopewatch" in tmpfiles and "/var/lib/slopewatch" in tmpfiles


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_unit_passes_systemd_analyze(tmp_path: Path) -> None:
    unit = tmp_path / "slopewatch-station.service"
    unit.write_text((DEPLOY / "slopewatch-station.service").read_text()
                    .replace("/usr/local/bin/slopewatch", shutil.which("true") or "/bin/true"))
    done = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True)
    problems = [line for line in done.stderr.splitlines() if "slopewatch-station.service" in line
                and "User" not in line and "Group" not in line]
    assert problems == [], done.stderr
