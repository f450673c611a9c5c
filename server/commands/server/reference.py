"""`slopewatch server reference`: show or promote the reference epoch."""

from __future__ import annotations

import argparse

from server.commands.server._common import add_config, open_ctx
from server.reference import promote_reference, reference_epoch
from server.reference_proposal import reference_proposal
from shared.clitools import print_json
from shared.errors import SlopewatchError

NAME = "reference"
HELP = "show the reference epoch and any proposed newer one, or promote a processed complete epoch to be it"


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
            decision = reference_proposal(ctx)
            print_json({"reference_epoch_id": reference_epoch(ctx), "proposed_reference": decision.epoch_id,
                        "proposal": decision.reason})
            return 0
        if args.epoch is None:
            raise SlopewatchError("reference promote: --epoch is required")
        requeued = promote_reference(ctx, args.epoch, reprocess_later=args.reprocess_later)
        print_json({"reference_epoch_id": args.epoch, "requeued": requeued})
    finally:
        ctx.close()
    return 0
