"""`slopewatch server token`: create, list and revoke API tokens (stored hashed)."""

from __future__ import annotations

import argparse

from server.commands.server._common import add_config, open_ctx
from server.tokens import ROLES, create_token, list_tokens, revoke_token
from shared.clitools import print_json
from shared.errors import SlopewatchError

NAME = "token"
HELP = "create (prints the secret once), list or revoke API tokens"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of token."""
    parser.add_argument("action", choices=["create", "list", "revoke"])
    parser.add_argument("--name", help="token name (create, revoke)")
    parser.add_argument("--role", choices=ROLES, default="read", help="read (hazard managers) or admin")
    add_config(parser)


def run(args: argparse.Namespace) -> int:
    """Do the token action."""
    ctx = open_ctx(args)
    try:
        if args.action == "list":
            print_json({"tokens": list_tokens(ctx)})
            return 0
        if not args.name:
            raise SlopewatchError(f"token {args.action}: --name is required")
        if args.action == "create":
            print_json({"name": args.name, "role": args.role, "token": create_token(ctx, args.name, args.role)})
        else:
            revoke_token(ctx, args.name)
            print_json({"revoked": args.name})
    finally:
        ctx.close()
    return 0
