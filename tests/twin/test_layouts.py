"""The second twin layout differs from the first on purpose; the default layout is the plain config."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from shared.cli import main as slopewatch
from shared.twin.api import load_twin_config
from shared.twin.config import LAYOUTS, TwinConfig, apply_layout, scenario_config
from shared.twin.fields import GridField
from shared.twin.imaging import _irradiance, sun_lit_fraction
from shared.twin.scene import epoch_state, scene_for


def _geometry(layout: str) -> dict[str, float]:
    """Where the stations are seen from the slope centre: view azimuth, height, incidence (degrees, metres)."""
    scene = scene_for(scenario_config("stable", seed=3, epochs=1, scale=0.04, layout=layout))
    cfg, frame = scene.config, scene.frame
    normal = frame.axes[2]
    out: dict[str, float] = {}
    for key, cam in scene.cameras.items():
        rel = np.asarray(cam.pose.centre_m) - frame.origin_m
        az = math.degrees(math.atan2(rel[0], rel[1]))
        out[f"{key}_view_deg"] = (az - cfg.facing_azimuth_deg + 180.0) % 360.0 - 180.0
        out[f"{key}_height_m"] = float(rel[2])
        out[f"{key}_incidence_deg"] = math.degrees(math.acos(abs(float(rel @ normal)) / float(np.linalg.norm(rel))))
    return out


def test_default_layout_is_the_plain_config() -> None:
    """saxe changes nothing: the demo, the tests and old twin.json files keep their scene."""
    plain = TwinConfig(scenario="saxe", seed=4, epochs=2, scale=0.05)
    assert scenario_config("saxe", seed=4, epochs=2, scale=0.05).model_dump() == plain.model_dump()
    assert scenario_config("saxe", seed=4, epochs=2, scale=0.05, layout="saxe") == plain
    with pytest.raises(ValueError, match="unknown layout 'ridge'"):
        scenario_config("saxe", layout="ridge")
    assert set(LAYOUTS) == {"saxe", "flank"}


def test_flank_layout_sees_the_slope_from_the_other_side_obliquely() -> None:
    saxe, flank = _geometry("saxe"), _geometry("flank")
    for key in ("left", "right"):
        assert abs(saxe[f"{key}_view_deg"]) < 15.0  # head-on
        assert flank[f"{key}_view_deg"] < -30.0  # from the slope's other flank
        assert saxe[f"{key}_height_m"] < 0.0 < flank[f"{key}_height_m"]  # below / above the slope centre
        assert 45.0 <= flank[f"{key}_incidence_deg"] <= 60.0
    assert flank["right_height_m"] > flank["left_height_m"]
    assert saxe["right_height_m"] < saxe["left_height_m"]


def test_flank_layout_has_a_low_sun_casting_shadows_and_other_ground() -> None:
    cfg = scenario_config("saxe", seed=3, epochs=2, scale=0.04, layout="flank")
    base = scenario_config("saxe", seed=3, epochs=2, scale=0.04)
    assert cfg.cast_shadows and not base.cast_shadows
    assert all(epoch_state(cfg, k).sun_elevation_deg < 20.0 for k in range(2))
    assert (cfg.palette, cfg.tone_contrast) != (base.palette, base.tone_contrast)
    assert cfg.detail_contrast != base.detail_contrast
    assert cfg.lobes[0].direction_deg != base.lobes[0].direction_deg
    scene = scene_for(cfg)
    state = epoch_state(cfg, 0)
    shadowed = _irradiance(scene, state.sun_azimuth_deg, state.sun_elevation_deg)
    cfg_lit = cfg.model_copy(update={"cast_shadows": False})
    lit = _irradiance(scene_for(cfg_lit), state.sun_azimuth_deg, state.sun_elevation_deg)
    dark = shadowed < lit - 0.2
    assert 0.01 < float(dark.mean()) < 0.5  # shadows, but not a dark slope
    assert (shadowed <= lit + 1e-6).all()  # a shadow only removes the direct sun


def test_sun_lit_fraction_follows_a_wall_with_a_penumbra() -> None:
    """A 10 m wall on flat ground, the sun 20 deg above the horizon behind it: shadow 10 / tan 20 = 27.5 m."""
    cell = 0.5
    h = np.zeros((20, 200), np.float32)
    h[:, 100:102] = 10.0
    grid = GridField(-50.0, -5.0, cell, h)
    el = math.radians(20.0)
    sun = np.array([math.cos(el), 0.0, math.sin(el)])  # towards +u: the wall's shadow falls to -u
    lit = sun_lit_fraction(grid, sun)[10]
    u = -50.0 + cell * np.arange(200)
    wall = -50.0 + cell * 100
    length = 10.0 / math.tan(el)
    assert (lit[(u > wall - length + 1.0) & (u < wall - 0.1)] == 0.0).all()
    assert (lit[u < wall - length - 1.5] == 1.0).all()
    assert (lit[u > wall + 1.5] == 1.0).all()
    edge = lit[(u > wall - length - 1.5) & (u < wall - length + 1.0)]
    assert ((edge > 0.0) & (edge < 1.0)).any()  # the penumbra: 27.5 m x 0.53 deg = 0.25 m wide
    assert np.array_equal(sun_lit_fraction(grid, np.array([0.0, 0.0, 1.0])), np.ones_like(h))


def test_cli_renders_a_layout_and_refuses_an_unknown_one(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "flank"
    assert slopewatch(["twin", "render", "--out", str(out), "--epochs", "1", "--seed", "5", "--scale", "0.03",
                       "--scenario", "stable", "--layout", "flank"]) == 0
    assert json.loads(capsys.readouterr().out)["layout"] == "flank"
    written = load_twin_config(out)
    flank = apply_layout(TwinConfig(), "flank")
    assert (written.layout, written.scenario, written.lobes) == ("flank", "stable", [])
    assert (written.view_azimuth_deg, written.cast_shadows, written.palette) == (
        flank.view_azimuth_deg, True, flank.palette)
    bad = tmp_path / "bad"
    assert slopewatch(["twin", "render", "--out", str(bad), "--scale", "0.03", "--layout", "ridge"]) == 1
    err = capsys.readouterr().err
    assert "--layout" in err and "ridge" in err and "flank" in err
    assert not bad.exists()
