"""`slopewatch station run`: the daemon in the foreground (systemd, runit, a shell...)."""

from __future__ import annotations

import argparse

from shared.config import load_config
from shared.config.station import StationConfig
from shared.log import setup_logging
from station.commands._common import add_config

NAME = "run"
HELP = "run the station daemon in the foreground (captures, uploads, telemetry, clock checks)"
DESCRIPTION = """\
Run the station daemon in the foreground until SIGTERM/SIGINT: captures on the schedule, uploads,
telemetry, clock checks. Normally systemd runs it (slopewatch-station.service); SIGHUP reloads
station.toml (an invalid file is refused and the running configuration kept).

examples:
  sudo systemctl start slopewatch-station                   # the normal way on a box
  slopewatch station run --config deploy/station/station.demo.toml   # by hand, e.g. the demo
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options."""
    add_config(parser)


def run(args: argparse.Namespace) -> int:
    """Start the daemon and block until SIGTERM/SIGINT."""
    from station.daemon import Daemon

    setup_logging(load_config(args.config, StationConfig).log_level)
    return Daemon(args.config).run()
