"""`slopewatch server serve`: API, ingest, pairing, workers, alerts and mail in one process."""

from __future__ import annotations

import argparse

from server.commands.server._common import add_config, open_ctx
from server.service import serve
from shared.log import setup_logging

NAME = "serve"
HELP = "run the REST API, inbox watcher, pairing, worker processes, alert rules and mail until stopped"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of serve."""
    add_config(parser)
    parser.add_argument("--workers", type=int, help="worker processes (default: processing.workers; 0 inline)")


def run(args: argparse.Namespace) -> int:
    """Serve (after checking that the database can be reached: serve migrates it itself)."""
    open_ctx(args, need_schema=False).close()
    setup_logging("info")
    return serve(args.config, workers=args.workers)
