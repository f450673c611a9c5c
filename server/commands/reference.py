"""`slopewatch server reference`: show or promote the reference epoch."""

from __future__ import annotations

import argparse

from server.commands._common import add_config, open_ctx
from server.reference import promote_reference, reference_epoch
from shared.clitools import print_json
from shared.errors import SlopewatchError

NAME = "reference"
HELP = "show the reference epoch, or promote a processed complete epoch to be the reference"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of reference."""
    parser.add_argument("action", choices=["show", "promote"])
    parser.add_argument("--epoch", type=int, help="epoch id to promote")
    parser.add_argument("--reprocess-later", action="store_true", help="requeue the epochs after it")
    add_config(parser)


def run(args: argparse.Namespace) -> int:
    """Show or promote."""
    ctx = open_ctx(args)
    try:
        if args.action == "show":
            print_json({"reference_epoch_id": reference_epoch(ctx)})
            return 0
        if args.epoch is None:
            raise SlopewatchError("reference promote: --epoch is required")
        requeued = promote_reference(ctx, args.epoch, reprocess_later=args.reprocess_later)
        print_json({"reference_epoch_id": args.epoch, "requeued": requeued})
    finally:
        ctx.close()
    return 0
