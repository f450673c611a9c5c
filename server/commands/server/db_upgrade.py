"""`slopewatch server db-upgrade`: apply the Alembic migrations."""

from __future__ import annotations

import argparse

from server.commands.server._common import add_config, open_ctx
from server.db.migrate import current_revision, head_revision, upgrade
from shared.clitools import print_json

NAME = "db-upgrade"
HELP = "bring the database schema up to date (Alembic migrations)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of db-upgrade."""
    add_config(parser)
    parser.add_argument("--revision", default="head", help="target revision (default: head)")


def run(args: argparse.Namespace) -> int:
    """Migrate."""
    ctx = open_ctx(args, need_schema=False)
    try:
        before = current_revision(ctx.engine)
        upgrade(ctx.engine, args.revision)
        print_json({"from": before, "to": current_revision(ctx.engine), "head": head_revision()})
    finally:
        ctx.close()
    return 0
