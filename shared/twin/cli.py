"""`slopewatch twin`: render the digital twin (commands in shared/twin/commands/)."""

from __future__ import annotations

from collections.abc import Sequence

from shared.clitools import run_commands


def main(argv: Sequence[str], prog: str = "slopewatch twin") -> int:
    """Run one twin command."""
    return run_commands("shared.twin.commands", __doc__ or "", argv, prog)
