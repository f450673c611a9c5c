"""Shared bits of the server commands: the --config option and opening the context."""

from __future__ import annotations

import argparse
import os

from server.context import ServerContext
from server.db.migrate import check_database
from shared.log import setup_logging

DEFAULT_CONFIG = "/etc/slopewatch/server.toml"


def add_config(parser: argparse.ArgumentParser) -> None:
    """The --config option (default $SLOPEWATCH_SERVER_CONFIG or /etc/slopewatch/server.toml)."""
    parser.add_argument("--config", default=os.environ.get("SLOPEWATCH_SERVER_CONFIG", DEFAULT_CONFIG),
                        help="server.toml (default: $SLOPEWATCH_SERVER_CONFIG or %(default)s)")


def open_ctx(args: argparse.Namespace, *, need_schema: bool = True) -> ServerContext:
    """Load the config named by --config, check the database (reachable, migrated) and set up logging."""
    ctx = ServerContext.open(args.config)
    try:
        check_database(ctx.engine, args.config, need_schema=need_schema)
    except BaseException:
        ctx.close()
        raise
    setup_logging(ctx.config.log_level)
    return ctx
