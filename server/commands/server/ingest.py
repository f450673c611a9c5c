"""`slopewatch server ingest`: one pass over the inboxes, then pairing (or keep polling with --loop)."""

from __future__ import annotations

import argparse
import time

from server.commands.server._common import add_config, open_ctx
from server.ingest.watcher import InboxWatcher
from server.pairing import pair_pending
from shared.clitools import print_json
from shared.log import get_logger

log = get_logger("server.ingest")

NAME = "ingest"
HELP = "take complete uploads from the station inboxes, archive them, write receipts and pair epochs"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ingest."""
    add_config(parser)
    parser.add_argument("--loop", action="store_true", help="keep polling every ingest.poll_interval_s")


def run(args: argparse.Namespace) -> int:
    """Ingest and pair."""
    ctx = open_ctx(args)
    watcher = InboxWatcher(ctx)
    try:
        while True:
            report: dict[str, object] = {}
            try:
                report.update(watcher.run_once().as_dict())
            except Exception as exc:  # pairing still runs: what did arrive is paired
                log.error("ingest_failed", exc_info=True, error=str(exc))
                report["error"] = f"{type(exc).__name__}: {exc}"[:500]
            report["new_epochs"] = pair_pending(ctx)
            if not args.loop:
                print_json(report)
                return 0
            time.sleep(ctx.config.ingest.poll_interval_s)
    except KeyboardInterrupt:
        return 130
    finally:
        ctx.close()
