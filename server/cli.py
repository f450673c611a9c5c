"""`slopewatch server`: commands in server/commands/, one module each."""

from __future__ import annotations

from collections.abc import Sequence

from shared.clitools import run_commands


def main(argv: Sequence[str], prog: str = "slopewatch server") -> int:
    """Run one server command."""
    return run_commands("server.commands", __doc__ or "", argv, prog)
