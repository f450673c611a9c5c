"""Twin folders rendered once per test session (small scales keep the whole area under a minute)."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared.twin.api import render_scene
from shared.twin.config import Lobe, TwinConfig, scenario_config


def moving_config() -> TwinConfig:
    """A planar slope and a fast lobe: blob centroids are then unbiased estimates of the projected centres.

    (On curved ground a blob's image centroid is not the projection of its centre; relief is covered by the
    ray-tracing tests instead.)
    """
    cfg = scenario_config("saxe", seed=11, epochs=3, scale=0.08)
    cfg.relief_scale = 0.0
    cfg.lobes = [Lobe(total_m=6.0, history="accelerating")]
    return cfg


@pytest.fixture(scope="session")
def saxe_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The default scenario, 3 epochs at scale 0.06."""
    out = tmp_path_factory.mktemp("twin") / "saxe"
    render_scene(scenario_config("saxe", seed=7, epochs=3, scale=0.06), out)
    return out


@pytest.fixture(scope="session")
def moving_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fast lobe on a planar slope, 3 epochs at scale 0.08."""
    out = tmp_path_factory.mktemp("twin") / "moving"
    render_scene(moving_config(), out)
    return out
