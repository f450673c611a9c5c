"""`slopewatch server alerts`: evaluate the alert rules now and send what is due."""

from __future__ import annotations

import argparse

from server.alerts.engine import evaluate
from server.commands.server._common import add_config, open_ctx
from server.mail import send_pending
from shared.clitools import print_json

NAME = "alerts"
HELP = "evaluate alert rules (thresholds on new epochs, station health) and send due e-mails"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of alerts."""
    add_config(parser)
    parser.add_argument("--no-health", action="store_true", help="only threshold rules on new epochs")
    parser.add_argument("--no-mail", action="store_true", help="queue notifications but do not send")


def run(args: argparse.Namespace) -> int:
    """Evaluate and send."""
    ctx = open_ctx(args)
    try:
        queued = evaluate(ctx, health=not args.no_health)
        out: dict[str, object] = {"queued": queued}
        if not args.no_mail:
            report = send_pending(ctx)
            out.update(sent=report.sent, waiting=report.failed, error=report.error)
    finally:
        ctx.close()
    print_json(out)
    return 0
