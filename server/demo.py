"""`slopewatch demo`: the whole system end to end on this machine, as far as it is built."""

from __future__ import annotations

import argparse
from collections.abc import Sequence


def main(argv: Sequence[str], prog: str = "slopewatch demo") -> int:
    """Run the end-to-end demo."""
    parser = argparse.ArgumentParser(prog=prog, description=__doc__)
    parser.add_argument("--out", default="slopewatch-demo", help="folder for everything the demo writes")
    parser.add_argument("--epochs", type=int, default=6, help="number of capture epochs to simulate")
    parser.parse_args(list(argv))
    print("slopewatch demo: nothing is built yet beyond the foundation; no results were produced.")
    return 1
