"""`slopewatch station queue list|retry`: the pictures waiting on the box."""

from __future__ import annotations

import argparse

from shared.clitools import print_json
from shared.errors import SlopewatchError
from shared.wire import format_utc
from station.commands._common import add_config, load, load_read_only, warn
from station.control import access_needed, submit_request
from station.spool import Spool

NAME = "queue"
HELP = "list the captures waiting for upload or receipt, or retry them now"
DESCRIPTION = """\
List the pictures waiting on the box (not yet uploaded, or uploaded and waiting for the server's
receipt) as JSON, or forget their failed attempts and quarantine and upload them again now.
`list` also works while station.toml is invalid (it reads the spool the daemon uses).

examples:
  slopewatch station queue list
  slopewatch station queue list | head -20
  sudo slopewatch station queue retry                      # every capture
  sudo slopewatch station queue retry 20260501T080000000Z-left-cam-0001
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options."""
    add_config(parser)
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    add_config(actions.add_parser("list", help="the queue as JSON"), nested=True)
    retry = actions.add_parser("retry", help="forget attempts/quarantine and upload again now")
    add_config(retry, nested=True)
    retry.add_argument("capture_ids", nargs="*", help="retry only these (default: all)")


def run(args: argparse.Namespace) -> int:
    """List or retry."""
    if args.action == "list":
        view = load_read_only(args, need_status=False)
        warn(view)
        spool = Spool(view.spool_dir, view.spool)
        captures = spool.captures()
        rows = []
        for q in captures:
            state = spool.state(q.capture_id)
            rows.append({"capture_id": q.capture_id, "file_name": q.file_name, "bytes": q.byte_size,
                         "captured_at_utc": format_utc(q.captured_at_utc), "attempts": state["attempts"],
                         "sent_at_utc": state["sent_at_utc"], "last_error": state["last_error"],
                         "quarantined": state["quarantined"], "reason": state["reason"]})
        print_json({"count": len(rows), "bytes": sum(q.byte_size for q in captures), "captures": rows})
        return 0
    cfg, paths = load(args)
    spool = Spool(cfg.spool_dir, cfg.spool)
    captures = spool.captures()
    known = {q.capture_id for q in captures}
    wanted = args.capture_ids or sorted(known)
    unknown = [c for c in wanted if c not in known]
    if unknown:
        raise SlopewatchError(f"not in the queue: {', '.join(unknown)}")
    try:
        for capture_id in wanted:
            spool.clear_state(capture_id)
    except PermissionError:
        raise SlopewatchError(f"no permission to change the upload bookkeeping in {spool.state_dir}; "
                              f"{access_needed(spool.state_dir, 'queue retry')}") from None
    request_id = submit_request(paths, "retry", command="queue retry")
    print_json({"retried": wanted, "request_id": request_id})
    return 0
