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
@pytest.mark.parametrize("name", ["slopewatch-station.service", "slopewatch-modem-link.service"])
def test_unit_passes_systemd_analyze(tmp_path: Path, name: str) -> None:
    unit = tmp_path / name
    unit.write_text((DEPLOY / name).read_text().replace("/usr/local/bin/slopewatch", shutil.which("true") or
                                                        "/bin/true").replace("/usr/sbin/pppd", "/bin/true"))
    done = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True)
    problems = [line for line in done.stderr.splitlines() if name in line
                and "User" not in line and "Group" not in line]
    assert problems == [], done.stderr


# ---- the unit's sandbox against the commands the daemon runs -------------------------------------------

# Tools that only work with privileges the sandbox takes away (setuid root, group dip, writes under /etc or /run)
NEEDS_PRIVILEGES = {"pon", "poff", "pppd", "sudo", "su", "pkexec", "mount", "umount", "ifup", "ifdown", "chat"}


def unit_settings(path: Path) -> dict[str, list[str]]:
    """Every `Key=value` of a unit file (a key may repeat; space-separated lists are split)."""
    out: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        if "=" in line and not line.lstrip().startswith(("#", ";", "[")):
            key, _, value = line.partition("=")
            out.setdefault(key.strip(), []).extend(value.split() if key.strip() != "ExecStart" else [value])
    return out


def polkit_grants(rule_text: str) -> dict[str, set[str]]:
    """The unit, verbs and user the polkit rule allows (read from the JavaScript's comparisons)."""
    import re

    return {"unit": set(re.findall(r'lookup\("unit"\) == "([^"]+)"', rule_text)),
            "verbs": set(re.findall(r'lookup\("verb"\) == "([^"]+)"', rule_text)),
            "user": set(re.findall(r'subject\.user == "([^"]+)"', rule_text))}


def sandbox_problems(argv: list[str], unit: dict[str, list[str]]) -> list[str]:
    """Why argv would fail under the unit's sandbox (empty = it can work)."""
    import os
    import shlex
    import stat

    problems = []
    if not argv or not argv[0].startswith("/"):
        return [f"{argv}: not an absolute path (the unit has no login PATH)"]
    programs = [argv[0]]
    if Path(argv[0]).name in ("sh", "bash") and "-c" in argv:
        script = argv[argv.index("-c") + 1]
        for segment in script.replace("&&", "|").replace(";", "|").split("|"):
            words = shlex.split(segment)
            if words:
                programs.append(words[0])
    no_new_privs = unit.get("NoNewPrivileges", ["no"])[-1] == "yes"
    for program in programs:
        name = Path(program).name
        if no_new_privs and name in NEEDS_PRIVILEGES:
            problems.append(f"{program}: needs root or group dip, but NoNewPrivileges=yes and User="
                            f"{unit.get('User')}")
        if no_new_privs and Path(program).exists() and os.stat(program).st_mode & (stat.S_ISUID | stat.S_ISGID):
            problems.append(f"{program}: setuid/setgid has no effect under NoNewPrivileges=yes")
    if Path(argv[0]).name == "systemctl":
        verb, target = argv[1], argv[2]
        rule = polkit_grants((DEPLOY / "50-slopewatch-modem-link.rules").read_text())
        if not (DEPLOY / target).exists():
            problems.append(f"{target}: no such unit in deploy/station")
        if target not in rule["unit"] or verb not in rule["verbs"] or unit["User"][-1] not in rule["user"]:
            problems.append(f"systemctl {verb} {target}: the polkit rule does not allow it for {unit['User']}")
    return problems


def daemon_commands(cfg: StationConfig) -> list[list[str]]:
    """Every external command station.toml makes the daemon run."""
    cmds = [cfg.modem.link_up_command, cfg.modem.link_down_command, cfg.modem.link_check_command]
    if isinstance(cfg.camera, Gphoto2Camera):
        cmds += [cfg.camera.usb_reset_command, cfg.camera.power_cycle_command]
    return [c for c in cmds if c]


def test_every_command_the_daemon_runs_works_under_the_units_sandbox() -> None:
    unit = unit_settings(DEPLOY / "slopewatch-station.service")
    assert unit["NoNewPrivileges"] == ["yes"] and unit["ProtectSystem"] == ["strict"]
    cfg = load_config(DEPLOY / "station.example.toml", StationConfig)
    commands = daemon_commands(cfg)
    assert len(commands) == 5
    for argv in commands:
        assert sandbox_problems(argv, unit) == [], argv
    # the model does catch what the issue found: `pon gsm` under NoNewPrivileges
    assert sandbox_problems(["/usr/bin/pon", "gsm"], unit)
    assert sandbox_problems(["/usr/bin/systemctl", "restart", "slopewatch-modem-link.service"], unit)
    link = unit_settings(DEPLOY / "slopewatch-modem-link.service")
    assert "pppd" in link["ExecStart"][0] and "NoNewPrivileges" not in link and "User" not in link


def test_unit_needs_its_volumes_and_waits_for_no_network_or_clock() -> None:
    unit = unit_settings(DEPLOY / "slopewatch-station.service")
    cfg = load_config(DEPLOY / "station.example.toml", StationConfig)
    assert {cfg.spool_dir, cfg.state_dir} <= set(unit["RequiresMountsFor"])
    assert {cfg.spool_dir, cfg.state_dir} <= set(unit["ReadWritePaths"])
    for key in ("Wants", "After", "Requires", "BindsTo"):
        assert not {"network-online.target", "time-sync.target"} & set(unit.get(key, [])), key
    assert any("--syntax-only" in v for v in unit["ExecStartPre"])


def test_udev_rules_reapply_on_change_and_pick_the_sensor_board_by_serial() -> None:
    rules = (DEPLOY / "90-slopewatch-camera.rules").read_text().replace("\\\n", " ")
    lines = [line for line in rules.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    assert len(lines) == 3 and all('ACTION=="add|change"' in line for line in lines)
    sensors = next(line for line in lines if "slopewatch-sensors" in line)
    assert 'ATTRS{serial}=="' in sensors
    if shutil.which("udevadm") and subprocess.run(["udevadm", "verify", "--help"], capture_output=True).returncode == 0:
        done = subprocess.run(["udevadm", "verify", str(DEPLOY / "90-slopewatch-camera.rules")],
                              capture_output=True, text=True)
        assert done.returncode == 0, done.stdout + done.stderr
