"""Configuration checked in context: names across server.toml and site.toml, ranges, windows, finite numbers.
Every refusal names the file, the key and the value."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared.config import ConfigError, load_config
from shared.config.context import check_context
from shared.config.server import ServerConfig
from shared.config.site import SiteConfig
from shared.config.station import StationConfig
from tests.server.factory import site_text

STATION = 'station_id = "left"\n[camera]\ntype = "fake"\n'
RULE = '[[alerts.rules]]\nname = "r1"\nquantity = "displacement"\nalert = 0.1\n'


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _context(tmp_path: Path, server_text: str, site: str | None = None) -> None:
    site_path = _write(tmp_path, "site.toml", site or site_text())
    server_path = _write(tmp_path, "server.toml", server_text)
    check_context(load_config(server_path, ServerConfig), load_config(site_path, SiteConfig), str(server_path),
                  str(site_path))


@pytest.mark.parametrize(("server_text", "expected"), [
    (RULE + 'point = "p9"\n', ["server.toml", "alerts.rules.0.point", "'p9'", "'r1'", "['p1', 'p2']"]),
    (RULE + 'zone = "scarp"\n', ["alerts.rules.0.zone", "'scarp'", "['lobe']"]),
    ('[pairing]\nleft_camera = "links"\n', ["pairing.left_camera", "'links'", "['left', 'right']"]),
    ('[pairing]\nright_camera = "rechts"\n', ["pairing.right_camera", "'rechts'"]),
    ('[pairing]\nleft_camera = "right"\n', ["pairing.right_camera", "another camera"]),
])
def test_server_names_missing_from_the_site_are_refused(tmp_path: Path, server_text: str,
                                                        expected: list[str]) -> None:
    with pytest.raises(ConfigError) as info:
        _context(tmp_path, server_text)
    message = str(info.value)
    for part in expected:
        assert part in message, message


def test_names_present_in_the_site_pass(tmp_path: Path) -> None:
    _context(tmp_path, RULE + 'point = "p1"\n' + RULE.replace("r1", "r2") + 'zone = "lobe"\n')


def test_server_context_open_and_init_check_the_context(tmp_path: Path) -> None:
    from server.context import ServerContext
    from server.service import init_server

    site = _write(tmp_path, "site.toml", site_text())
    server = _write(tmp_path, "server.toml", f'data_dir = "{tmp_path / "d"}"\nsite_file = "{site}"\n'
                    f'database_url = "sqlite:///{tmp_path / "d.db"}"\n' + RULE + 'point = "nowhere"\n')
    with pytest.raises(ConfigError, match=r"alerts\.rules\.0\.point"):
        ServerContext.open(server)
    with pytest.raises(ConfigError, match=r"pairing\.left_camera"):
        init_server(tmp_path / "srv", site, pairing={"left_camera": "links"})
    assert not (tmp_path / "srv" / "server.toml").exists()


def test_two_cameras_with_one_station_id(tmp_path: Path) -> None:
    text = site_text().replace('station_id = "box-right"', 'station_id = "box-left"')
    with pytest.raises(ConfigError) as info:
        load_config(_write(tmp_path, "site.toml", text), SiteConfig)
    assert "site.toml" in str(info.value) and "'box-left'" in str(info.value) and "'left'" in str(info.value)


@pytest.mark.parametrize(("name", "text", "expected"), [
    ("server.toml", "[alerts.health]\ntemperature_min_c = 70.0\n", ["alerts.health", "temperature_min_c 70",
                                                                     "temperature_max_c 60"]),
    ("server.toml", "[alerts.health]\ntemperature_min_c = 5.0\ntemperature_max_c = 5.0\n", ["temperature_min_c 5"]),
    ("station.toml", STATION + "[rules]\nmin_temperature_c = 10.0\nmax_temperature_c = -5.0\n",
     ["rules", "min_temperature_c 10", "max_temperature_c -5"]),
    ("station.toml", STATION + '[upload]\nwindows_utc = ["10:00-10:00"]\n', ["upload.windows_utc", "10:00-10:00",
                                                                             "empty"]),
    ("station.toml", STATION + '[upload]\nwindows_utc = ["00:00-24:00", "22:00-24:30"]\n',
     ["upload.windows_utc", "22:00-24:30"]),
    ("server.toml", "[ingest]\npoll_interval_s = inf\n", ["ingest.poll_interval_s", "inf", "finite"]),
    ("server.toml", "[alerts]\nevaluate_interval_s = inf\n", ["alerts.evaluate_interval_s", "inf"]),
    ("server.toml", "[pairing]\ntimeout_s = nan\n", ["pairing.timeout_s", "nan"]),
    ("server.toml", "[alerts.health]\nbattery_low_v = -inf\n", ["alerts.health.battery_low_v", "-inf"]),
    ("station.toml", STATION + "[upload]\npoll_interval_s = inf\n", ["upload.poll_interval_s", "inf"]),
    ("station.toml", STATION + "[schedule]\ntelemetry_interval_min = inf\n", ["schedule.telemetry_interval_min"]),
    ("station.toml", STATION + "[spool]\nhigh_water_fraction = nan\n", ["spool.high_water_fraction", "nan"]),
])
def test_single_file_checks_name_key_and_value(tmp_path: Path, name: str, text: str, expected: list[str]) -> None:
    model = ServerConfig if name == "server.toml" else StationConfig
    with pytest.raises(ConfigError) as info:
        load_config(_write(tmp_path, name, text), model)
    message = str(info.value)
    assert name in message
    for part in expected:
        assert part in message, message


def test_a_window_across_midnight_and_one_to_24_00_are_fine(tmp_path: Path) -> None:
    config = load_config(_write(tmp_path, "station.toml", STATION + '[upload]\nwindows_utc = ["22:00-02:00", '
                                '"12:00-24:00"]\n'), StationConfig)
    assert config.upload.windows_utc == ["22:00-02:00", "12:00-24:00"]
