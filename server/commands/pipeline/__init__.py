"""`slopewatch pipeline`: the photogrammetric stages run on files (one module per command)."""

from __future__ import annotations

from collections.abc import Sequence

from shared.clitools import run_commands


def main(argv: Sequence[str], prog: str = "slopewatch pipeline") -> int:
    """Run one pipeline command."""
    return run_commands(__name__, __doc__ or "", argv, prog)
