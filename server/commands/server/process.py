"""`slopewatch server process`: run queued epochs through the stages (a worker with --loop)."""

from __future__ import annotations

import argparse

from server.commands.server._common import add_config, open_ctx
from server.processing.worker import process_available, worker_loop
from shared.clitools import print_json

NAME = "process"
HELP = "process queued epochs with the configured stages; --loop runs as a worker until SIGTERM"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of process."""
    add_config(parser)
    parser.add_argument("--max-jobs", type=int, help="stop after this many epochs")
    parser.add_argument("--loop", action="store_true", help="run as a worker process until stopped")


def run(args: argparse.Namespace) -> int:
    """Process."""
    if args.loop:
        worker_loop(args.config)
        return 0
    ctx = open_ctx(args)
    try:
        outcomes = process_available(ctx, max_jobs=args.max_jobs)
    finally:
        ctx.close()
    print_json({"outcomes": outcomes})
    return 1 if "failed" in outcomes else 0
