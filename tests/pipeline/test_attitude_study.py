"""Attitude-error study (seed 002 Table 1): forward intersection, Monte Carlo, CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from server.pipeline.attitude import (
    SEED_002_SIGMA_DEG,
    compare_with_seed,
    monte_carlo,
    saxe_geometry,
    table_statistics,
)
from shared.cli import main


def test_no_attitude_error_no_coordinate_error() -> None:
    g = saxe_geometry()
    e = monte_carlo(g, (0.0, 0.0, 0.0), 5, 0)
    assert np.abs(e).max() < 1e-8


def test_pan_error_of_one_camera_gives_the_parallax_depth_error() -> None:
    # depth error = D^2 / B * dphi for a point straight ahead (seed 002: 0.01 deg phi -> > 45 cm)
    d, b = 600.0, 150.0
    g = saxe_geometry((d,), baseline_m=b, right_height_m=0.0, elevation_deg=(0.0,), lateral_m=(0.0,))
    sigma = 0.01
    e = monte_carlo(g, (0.0, sigma, 0.0), 400, 1, perturb="left", axes="camera")
    horiz = np.sqrt(np.mean(e[:, 0, 0] ** 2 + e[:, 0, 1] ** 2))
    assert horiz == pytest.approx(d * d / b * math.radians(sigma), rel=0.1)
    assert horiz > 0.40


def test_errors_grow_with_distance_and_statistics_are_consistent() -> None:
    g = saxe_geometry()
    e = monte_carlo(g, SEED_002_SIGMA_DEG, 300, 2)
    s = table_statistics(e, g.distances_m)
    for axis in ("east", "north", "height"):
        rms = [s[axis][round(d)][0] for d in g.distances_m]
        assert rms == sorted(rms)
        for _, (r, mx, mn, pct) in s[axis].items():
            assert mn < 0 < mx and 0 <= pct <= 100 and r <= max(mx, -mn)


def test_default_reading_reproduces_seed_table_1() -> None:
    g = saxe_geometry()
    e = monte_carlo(g, SEED_002_SIGMA_DEG, 1000, 0, perturb="left", axes="world-opk")
    c = compare_with_seed(table_statistics(e, g.distances_m))
    assert c["cells"] == 15
    assert c["rms_diff_rms_m"] < 0.015
    assert c["rms_diff_max_abs_m"] < 0.03
    # independent errors on both boxes are clearly worse than the paper's table
    both = monte_carlo(g, SEED_002_SIGMA_DEG, 1000, 0, perturb="both", axes="world-opk")
    assert compare_with_seed(table_statistics(both, g.distances_m))["rms_diff_rms_m"] > c["rms_diff_rms_m"]


def test_cli_json_and_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["pipeline", "attitude-study", "--draws", "200", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert set(d["statistics"]) == {"east", "north", "height"}
    assert d["statistics"]["east"]["480"]["rms_m"] > 0
    assert d["comparison"]["cells"] == 15
    assert main(["pipeline", "attitude-study", "--draws", "3"]) == 1
    assert "--draws" in capsys.readouterr().err
    assert main(["pipeline", "attitude-study", "--elevation-deg", "10"]) == 1
