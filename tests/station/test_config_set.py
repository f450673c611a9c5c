"""`station config set` on a commented station.toml: only the key's line changes; mode and group survive."""

from __future__ import annotations

import os
import stat
import tomllib
from pathlib import Path

from tests.station.helpers import ROOT, cli

EXAMPLE = ROOT / "deploy" / "station" / "station.example.toml"


def _installed_copy(tmp_path: Path) -> tuple[Path, int]:
    """station.toml as README installs it: 0640, group of the daemon's account (another group here)."""
    config = tmp_path / "station.toml"
    config.write_text(EXAMPLE.read_text())
    gid = 1 if os.geteuid() == 0 and os.getgid() != 1 else os.getgid()
    os.chown(config, -1, gid)
    os.chmod(config, 0o640)
    return config, gid


def test_set_changes_only_the_keys_line_and_keeps_mode_and_group(tmp_path: Path) -> None:
    config, gid = _installed_copy(tmp_path)
    source = config.read_text()
    cli(config, "config", "set", "schedule.capture_cron", "0 7-17 * * *")
    assert config.read_text() == source.replace('capture_cron = "0 8-16/2 * * *"', 'capture_cron = "0 7-17 * * *"')
    cli(config, "config", "set", "upload.windows_utc", '["09:00-09:30"]')
    assert 'windows_utc = ["09:00-09:30"]   # empty list = upload whenever there is work\n' in config.read_text()
    info = config.stat()
    assert stat.S_IMODE(info.st_mode) == 0o640 and info.st_gid == gid


def test_a_key_missing_from_the_file_is_added_under_its_table_keeping_comments(tmp_path: Path) -> None:
    config, _ = _installed_copy(tmp_path)
    comments = [line for line in config.read_text().splitlines() if line.lstrip().startswith("#")]
    cli(config, "config", "set", "rules.min_temperature_c", "-15")
    text = config.read_text()
    assert all(line in text.splitlines() for line in comments)
    assert tomllib.loads(text)["rules"] == {"min_battery_v": 11.5, "min_temperature_c": -15}
    assert cli(config, "config", "validate", "--syntax-only").returncode == 0


def test_a_line_edit_that_would_not_parse_falls_back_to_a_full_rewrite(tmp_path: Path) -> None:
    config, _ = _installed_copy(tmp_path)
    config.write_text(config.read_text().replace('usb_reset_command = ["/usr/bin/usbreset", "04a9:3199"]',
                                                 'usb_reset_command = [\n  "/usr/bin/usbreset",\n  "04a9:3199",\n]'))
    cli(config, "config", "set", "camera.usb_reset_command", '["/usr/local/sbin/reset-cam"]')
    assert tomllib.loads(config.read_text())["camera"]["usb_reset_command"] == ["/usr/local/sbin/reset-cam"]
    assert stat.S_IMODE(config.stat().st_mode) == 0o640


def test_errors_name_the_key_as_written_in_the_file(tmp_path: Path) -> None:
    config = tmp_path / "station.toml"
    config.write_text('station_id = "left"\n[camera]\ntype = "gphoto2"\niso = -5\n[upload.transport]\n'
                      'type = "sftp"\nhost = "x"\nusername = "u"\nkey_file = "k"\nknown_hosts_file = "k"\nport = 0\n')
    bad = cli(config, "config", "validate", check=False)
    assert bad.returncode == 1
    assert "key 'camera.iso'" in bad.stderr and "key 'upload.transport.port'" in bad.stderr
    assert "gphoto2.iso" not in bad.stderr and "sftp.port" not in bad.stderr


def test_help_texts_show_examples() -> None:
    for command in ("status", "check", "logs", "capture-now", "config", "queue", "run"):
        done = cli(Path("/nonexistent.toml"), command, "--help", check=False)
        assert done.returncode == 0 and "examples:" in done.stdout and "slopewatch station" in done.stdout, command
