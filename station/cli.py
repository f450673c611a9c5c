"""`slopewatch station`: commands in station/commands/, one module each."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Sequence

from shared.clitools import run_commands


def main(argv: Sequence[str], prog: str = "slopewatch station") -> int:
    """Run one station command; a reader that stops early (`| head`) ends it quietly."""
    try:
        code = run_commands("station.commands", __doc__ or "", argv, prog)
        sys.stdout.flush()
    except BrokenPipeError:
        # the reader is gone: point stdout at /dev/null so the interpreter's final flush stays quiet
        with contextlib.suppress(OSError, ValueError, AttributeError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        return 0
    return code
