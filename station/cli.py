"""`slopewatch station`: commands in station/commands/, one module each."""

from __future__ import annotations

from collections.abc import Sequence

from shared.clitools import run_commands


def main(argv: Sequence[str], prog: str = "slopewatch station") -> int:
    """Run one station command (shared.cli.main ends it quietly when the reader stops early)."""
    return run_commands("station.commands", __doc__ or "", argv, prog)
