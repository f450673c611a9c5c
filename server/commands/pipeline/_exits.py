"""Exit codes of the pipeline commands, and the one place a refusal by the data becomes one.

0 done; 1 bad input or a fault (shared/cli.py prints the message); 2 usage (argparse); 3 the data refused
the epoch (fog, too few inliers, poor coverage, incomplete pair, no reference: server/epoch/refusals.py,
the same verdict the server's queue gives); 4 an iterative fit did not converge (nothing written).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import TypeVar

from server.epoch.refusals import classify

EXIT_OK = 0
EXIT_FAULT = 1
EXIT_USAGE = 2
EXIT_REJECTED = 3
EXIT_UNCONVERGED = 4

T = TypeVar("T")


def rejected(command: str, cause: str, reason: str) -> int:
    """Print a refusal by the data on stderr; the exit code that says so."""
    print(f"slopewatch pipeline {command}: rejected ({cause}): {reason}", file=sys.stderr)
    return EXIT_REJECTED


def call_service(command: str, fn: Callable[[], T]) -> T | int:
    """Run a service call; a refusal by the data becomes EXIT_REJECTED, anything else propagates."""
    try:
        return fn()
    except Exception as exc:
        outcome = classify(exc)
        if outcome.verdict != "rejected":
            raise
        return rejected(command, outcome.cause, outcome.reason)
