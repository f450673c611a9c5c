"""`slopewatch station run`: the daemon in the foreground (systemd, runit, a shell...)."""

from __future__ import annotations

import argparse

from shared.config import load_config
from shared.config.station import StationConfig
from shared.log import setup_logging
from station.commands._common import add_config

NAME = "run"
HELP = "run the station daemon in the foreground (captures, uploads, telemetry, clock checks)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options."""
    add_config(parser)


def run(args: argparse.Namespace) -> int:
    """Start the daemon and block until SIGTERM/SIGINT."""
    from station.daemon import Daemon

    setup_logging(load_config(args.config, StationConfig).log_level)
    return Daemon(args.config).run()
