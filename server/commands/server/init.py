"""`slopewatch server init`: create a data dir, server.toml, database and station inboxes for a site."""

from __future__ import annotations

import argparse

from server.service import init_server
from shared.clitools import print_json

NAME = "init"
HELP = "create a server data dir with server.toml, the database and one inbox per station of a site.toml"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of init."""
    parser.add_argument("--data-dir", required=True, help="folder for archive, products, inboxes, server.toml")
    parser.add_argument("--site", required=True, help="the installation's site.toml")
    parser.add_argument("--database-url", help="SQLAlchemy URL (default: SQLite in the data dir)")
    parser.add_argument("--recipient", action="append", default=[], help="alert e-mail address (repeatable)")
    parser.add_argument("--smtp-host", default="127.0.0.1")
    parser.add_argument("--smtp-port", type=int, default=25)
    parser.add_argument("--port", type=int, default=8080, help="API port")
    parser.add_argument("--stage", action="append",
                        help="processing stage (repeatable; default: the measuring chain verify, stabilise, "
                             "surface, change)")
    parser.add_argument("--force", action="store_true", help="replace an existing server.toml")


def run(args: argparse.Namespace) -> int:
    """Write the config and prepare the database."""
    path = init_server(args.data_dir, args.site, database_url=args.database_url, recipients=args.recipient,
                       smtp_host=args.smtp_host, smtp_port=args.smtp_port, stages=args.stage,
                       listen_port=args.port, overwrite=args.force)
    print_json({"config": str(path)})
    return 0
