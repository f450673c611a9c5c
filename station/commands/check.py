"""`slopewatch station check`: test every part of the box once, one line per item with OK / FAIL and the fix."""

from __future__ import annotations

import argparse
import sys

from shared.clitools import print_json
from shared.config import ConfigError, load_config
from shared.config.station import StationConfig
from shared.errors import SlopewatchError
from station.checks import Checker, CheckResult, fail
from station.commands._common import add_config

NAME = "check"
HELP = "test the box now: camera (a real shot), sensors, modem, clock, spool, key files, host key, upload"
DESCRIPTION = """\
Test every part of the station once, in the order you would fix them, and print one line per item:
OK, FAIL (with the fix) or SKIP (not fitted). The camera takes a real picture now (through the
running daemon when there is one); that picture is queued and uploaded like any other, and the
check waits for the server's receipt. Exit 0 when nothing failed, 1 otherwise.

examples:
  sudo slopewatch station check
  sudo slopewatch station check --receipt-wait-s 600     # a slow link or a busy server
  sudo slopewatch station check --json
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options."""
    add_config(parser)
    parser.add_argument("--receipt-wait-s", type=float, default=120.0, metavar="S",
                        help="how long to wait for the test upload's receipt (default 120 s)")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")


def run(args: argparse.Namespace) -> int:
    """Run the checks and print them."""
    if args.receipt_wait_s <= 0:
        raise SlopewatchError(f"--receipt-wait-s must be > 0, got {args.receipt_wait_s}")
    def show(result: CheckResult) -> None:
        if not args.json:
            sys.stdout.write(result.line() + "\n")
            sys.stdout.flush()

    try:
        cfg = load_config(args.config, StationConfig)
    except ConfigError as exc:
        results = [fail("config", " ".join(str(exc).split()), "correct the named key in the file "
                                                               "(`slopewatch station config validate`)")]
        show(results[0])
    else:
        show(CheckResult("config", "OK", f"{args.config} is valid (station {cfg.station_id})"))
        results = Checker(cfg, args.receipt_wait_s).run(show)
    if args.json:
        print_json({"ok": all(r.state != "FAIL" for r in results), "checks": [r.as_dict() for r in results]})
    return 0 if all(r.state != "FAIL" for r in results) else 1
