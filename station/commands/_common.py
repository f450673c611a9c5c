"""Helpers shared by the station commands."""

from __future__ import annotations

import argparse

from shared.config import load_config
from shared.config.station import DEFAULT_STATION_CONFIG, StationConfig
from station.control import Paths


def add_config(parser: argparse.ArgumentParser, nested: bool = False) -> None:
    """The --config option every station command takes (nested: on a sub-action, accepted there too)."""
    parser.add_argument("--config", default=argparse.SUPPRESS if nested else DEFAULT_STATION_CONFIG,
                        metavar="PATH",
                        help=f"station.toml (default {DEFAULT_STATION_CONFIG})")


def load(args: argparse.Namespace) -> tuple[StationConfig, Paths]:
    """Load the configuration and the daemon's state paths."""
    cfg = load_config(args.config, StationConfig)
    return cfg, Paths(cfg.state_dir)
