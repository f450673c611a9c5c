"""`slopewatch station logs`: the daemon's recent log lines (state_dir/daemon.log)."""

from __future__ import annotations

import argparse
import collections
import sys

from shared.errors import SlopewatchError
from station.commands._common import add_config, load

NAME = "logs"
HELP = "print the daemon's last log lines (key=value, one event per line)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options."""
    add_config(parser)
    parser.add_argument("-n", "--lines", type=int, default=50, help="how many lines (default 50)")
    parser.add_argument("--grep", default=None, metavar="TEXT", help="only lines containing TEXT")


def run(args: argparse.Namespace) -> int:
    """Tail the log file."""
    _, paths = load(args)
    if args.lines <= 0:
        raise SlopewatchError(f"--lines must be positive, got {args.lines}")
    if not paths.log.exists():
        raise SlopewatchError(f"no daemon log at {paths.log} (has the daemon run? under systemd see journalctl)")
    tail: collections.deque[str] = collections.deque(maxlen=args.lines)
    with open(paths.log, encoding="utf-8", errors="replace") as handle:
        for line in handle:
            if args.grep is None or args.grep in line:
                tail.append(line)
    sys.stdout.writelines(tail)
    return 0
