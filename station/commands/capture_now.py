"""`slopewatch station capture-now`: ask the running daemon for one capture outside the schedule."""

from __future__ import annotations

import argparse

from shared.clitools import print_json
from shared.errors import SlopewatchError
from station.commands._common import add_config, load
from station.control import daemon_pid, submit_request, wait_result

NAME = "capture-now"
HELP = "take one picture now through the running daemon (queued like a scheduled one)"
DESCRIPTION = """\
Ask the running daemon for one picture now, outside the schedule. It goes through the same checks
(battery, temperature window, spool space) unless --force, and is queued and uploaded like a
scheduled one. Needs root or the group owning the state folder's requests/.

examples:
  sudo slopewatch station capture-now                 # queue it and return
  sudo slopewatch station capture-now --wait-s 90     # wait for the result (exit 1 if not stored)
  sudo slopewatch station capture-now --force --wait-s 90   # ignore the battery/temperature rules
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options."""
    add_config(parser)
    parser.add_argument("--force", action="store_true", help="ignore the battery/temperature skip rules")
    parser.add_argument("--wait-s", type=float, default=0.0, metavar="S",
                        help="wait up to S seconds for the result (default: return at once)")


def run(args: argparse.Namespace) -> int:
    """Queue the request; optionally wait for its outcome."""
    _, paths = load(args)
    if args.wait_s < 0:
        raise SlopewatchError(f"--wait-s must be >= 0, got {args.wait_s}")
    if daemon_pid(paths) is None:
        raise SlopewatchError(f"no station daemon is running (no live pid in {paths.pid}); "
                              "start it with `slopewatch station run`")
    request_id = submit_request(paths, "capture-now", command="capture-now", force=args.force)
    if args.wait_s == 0:
        print_json({"queued": True, "request_id": request_id})
        return 0
    result = wait_result(paths, request_id, args.wait_s)
    if result is None:
        print_json({"queued": True, "request_id": request_id, "result": None})
        return 0
    print_json({"queued": True, "request_id": request_id, **result})
    return 0 if result.get("result") == "stored" else 1
