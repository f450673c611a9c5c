"""Configuration errors name the file, the key, the bad value and what was expected."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared.config import ConfigError, load_config
from shared.config.server import ServerConfig
from shared.config.site import SiteConfig
from shared.config.station import StationConfig

SITE = """
site_id = "saxe"
crs_epsg = 32632
depth_range_m = [450.0, 700.0]

[cameras.left]
station_id = "left"
width_px = 5616
height_px = 3744
fx_px = 7800.0
fy_px = 7800.0
cx_px = 2808.0
cy_px = 1872.0
k1 = -0.02

[cameras.left.orientation]
x_m = 1000.0
y_m = 2000.0
z_m = 1500.0
omega_deg = 90.0
phi_deg = 0.0
kappa_deg = 0.0
"""


def write(tmp_path: Path, text: str, name: str = "site.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_valid_site_loads(tmp_path: Path) -> None:
    site = load_config(write(tmp_path, SITE), SiteConfig)
    assert site.cameras["left"].k1 == -0.02
    assert site.cameras["left"].orientation is not None
    assert site.depth_range_m == (450.0, 700.0)


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        ("k1 = -0.02", "k1 = -0.02\nk4 = 0.1", ["key 'cameras.left.k4'", "unknown key", "0.1"]),
        ("fx_px = 7800.0", 'fx_px = "long"', ["key 'cameras.left.fx_px'", "'long'", "expected"]),
        ("fx_px = 7800.0", "fx_px = -5.0", ["key 'cameras.left.fx_px'", "-5.0", "greater than 0"]),
        ("crs_epsg = 32632\n", "", ["key 'crs_epsg'", "missing"]),
        ("cx_px = 2808.0", "cx_px = 9000.0", ["principal point", "outside"]),
        ("depth_range_m = [450.0, 700.0]", "depth_range_m = [700.0, 450.0]", ["depth_range_m", "near < far"]),
    ],
)
def test_site_errors_name_file_key_value(tmp_path: Path, old: str, new: str, expected: list[str]) -> None:
    path = write(tmp_path, SITE.replace(old, new))
    with pytest.raises(ConfigError) as info:
        load_config(path, SiteConfig)
    message = str(info.value)
    assert message.startswith(str(path))
    for words in expected:
        assert words in message


def test_not_toml_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(write(tmp_path, "a = = 1"), SiteConfig)
    with pytest.raises(ConfigError, match="cannot read the file"):
        load_config(tmp_path / "absent.toml", SiteConfig)


def test_station_camera_type_is_a_discriminated_union(tmp_path: Path) -> None:
    ok = write(tmp_path, 'station_id = "left"\n[camera]\ntype = "gphoto2"\niso = 200\n', "station.toml")
    assert load_config(ok, StationConfig).camera.type == "gphoto2"
    bad = write(tmp_path, 'station_id = "left"\n[camera]\ntype = "webcam"\n', "bad.toml")
    with pytest.raises(ConfigError) as info:
        load_config(bad, StationConfig)
    assert "key 'camera'" in str(info.value)
    assert "'webcam'" in str(info.value)


def test_server_defaults_and_unknown_key(tmp_path: Path) -> None:
    assert load_config(write(tmp_path, "", "server.toml"), ServerConfig).listen_port == 8080
    with pytest.raises(ConfigError, match="key 'listen_prot': unknown key"):
        load_config(write(tmp_path, "listen_prot = 80\n", "server.toml"), ServerConfig)
