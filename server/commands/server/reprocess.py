"""`slopewatch server reprocess`: queue the archive of a time range as a batch and follow its progress."""

from __future__ import annotations

import argparse
import json
import sys
import time

from server.commands.server._common import add_config, open_ctx
from server.context import ServerContext
from shared.errors import SlopewatchError

NAME = "reprocess"
HELP = "reprocess the archive epochs of a time range (a batch behind live epochs), with a progress bar"
DESCRIPTION = """\
Queue every epoch with --from <= time < --to (a DATE includes that whole day) as one batch, behind the live
epochs (always processed first), and print its progress counted in the database: done, rejected, failed,
left, epochs per minute and time left. The jobs are run by the workers: `server serve` (executor = 'local')
or `server worker` on each host (executor = 'celery'; this command also hands them the due jobs while it
watches). Reprocessed epochs update the series but send no alert mail: the batch ends with one summary line.
Ctrl-C only stops watching; re-attach with --watch BATCH.

  slopewatch server reprocess --config server.toml --from 2025-01-01 --to 2025-12-31
  slopewatch server reprocess --config server.toml --from 2025-06-01 --to 2025-06-30 --stages change --priority low
  slopewatch server reprocess --config server.toml --watch 3
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of reprocess."""
    add_config(parser)
    parser.add_argument("--from", dest="start", metavar="DATE", help="first day (YYYY-MM-DD) or UTC time")
    parser.add_argument("--to", dest="end", metavar="DATE", help="last day (included) or UTC time (excluded)")
    parser.add_argument("--stages", nargs="+", metavar="STAGE",
                        help="re-run only these stages and the configured stages after them (default: all)")
    parser.add_argument("--priority", choices=["normal", "low"], default="normal",
                        help="among archive batches (live epochs always go first); default %(default)s")
    parser.add_argument("--watch", type=int, metavar="BATCH", help="re-attach to a batch's progress")
    parser.add_argument("--detach", action="store_true", help="queue the batch and return without watching")
    parser.add_argument("--json", action="store_true", help="print progress as one JSON object a line")
    parser.add_argument("--interval-s", type=float, default=2.0, help="seconds between progress updates")


def run(args: argparse.Namespace) -> int:
    """Queue a batch (or take --watch's) and print its progress until it is finished."""
    from server.processing.batches import create_batch, parse_when
    if args.watch is None and (args.start is None or args.end is None):
        raise SlopewatchError("give --from DATE and --to DATE to queue a batch, or --watch BATCH to follow one")
    if args.watch is not None and (args.start or args.end or args.stages):
        raise SlopewatchError("--watch BATCH follows an existing batch: leave out --from, --to and --stages")
    if args.interval_s <= 0:
        raise SlopewatchError(f"--interval-s {args.interval_s:g}: must be > 0")
    ctx = open_ctx(args)
    try:
        batch_id = args.watch
        if batch_id is None:
            queued = create_batch(ctx, parse_when(args.start, "--from"), parse_when(args.end, "--to", end_of_day=True),
                                  args.stages, args.priority)
            batch_id = queued.batch_id
            _say(args, {"batch_id": queued.batch_id, "queued": queued.total, "stages": queued.stages,
                        "skipped_busy": queued.skipped_busy, "skipped_reference": queued.skipped_reference},
                 f"batch {queued.batch_id}: {queued.total} epochs queued (stages {', '.join(queued.stages)}; "
                 f"skipped: {queued.skipped_busy} already queued, {queued.skipped_reference} reference); "
                 f"re-attach with --watch {queued.batch_id}")
            if args.detach:
                return 0
        return _watch(ctx, args, batch_id)
    finally:
        ctx.close()


def _watch(ctx: ServerContext, args: argparse.Namespace, batch_id: int) -> int:
    from server.processing.batches import progress
    from server.processing.dispatch import dispatch
    celery = ctx.config.processing.executor == "celery"
    if not celery and not _local_worker_seen(ctx):
        print(f"no worker has been seen in the last {ctx.config.processing.worker_timeout_s:g} s: batch {batch_id} "
              "waits for `slopewatch server serve` (its workers) or `slopewatch server process`", file=sys.stderr,
              flush=True)
    last = None
    try:
        while True:
            if celery:
                dispatch(ctx)
            now = progress(ctx, batch_id)
            if args.json:
                if now != last:
                    print(json.dumps(now.as_dict()), flush=True)
            elif sys.stdout.isatty():
                print("\r" + now.line(), end="", flush=True)
            elif last is None or (now.finished_epochs, now.left) != (last.finished_epochs, last.left):
                print(now.line(), flush=True)
            last = now
            if now.finished:
                if not args.json:
                    print(("\n" if sys.stdout.isatty() else "") + (now.summary or ""), flush=True)
                return 1 if now.failed else 0
            time.sleep(args.interval_s)
    except KeyboardInterrupt:
        print(f"\nstopped watching; the batch goes on: --watch {batch_id}", file=sys.stderr)
        return 130


def _local_worker_seen(ctx: ServerContext) -> bool:
    """True when a local worker process beat within worker_timeout_s (idle ones beat every poll)."""
    from datetime import timedelta

    from sqlalchemy import func, select

    from server.context import now_utc
    from server.db.models import Worker
    since = now_utc() - timedelta(seconds=ctx.config.processing.worker_timeout_s)
    with ctx.sessions() as s:
        return bool(s.scalar(select(func.count()).select_from(Worker).where(
            Worker.stopped_at.is_(None), Worker.seen_at >= since, Worker.executor == "local")))


def _say(args: argparse.Namespace, doc: dict[str, object], text: str) -> None:
    print(json.dumps(doc) if args.json else text, flush=True)
