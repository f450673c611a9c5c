"""`slopewatch server token`: create, list and revoke API tokens (stored hashed)."""

from __future__ import annotations

import argparse
from datetime import timedelta

from server.commands.server._common import add_config, open_ctx
from server.context import now_utc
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
    parser.add_argument("--expires-days", type=float, help="create: the token stops working after this many days "
                        "(default: never)")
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
            expires = None
            if args.expires_days is not None:
                if not 0 < args.expires_days <= 36_500:
                    raise SlopewatchError(f"token create: --expires-days {args.expires_days:g}: expected 0 < days "
                                          "<= 36500")
                expires = now_utc() + timedelta(days=args.expires_days)
            secret = create_token(ctx, args.name, args.role, expires)
            print_json({"name": args.name, "role": args.role, "token": secret,
                        "expires_at": expires.isoformat() if expires else None})
        else:
            revoke_token(ctx, args.name)
            print_json({"revoked": args.name})
    finally:
        ctx.close()
    return 0
