"""`slopewatch demo`: the whole system end to end on this machine, with the digital twin as the slope."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path


def main(argv: Sequence[str], prog: str = "slopewatch demo") -> int:
    """Run the end-to-end demo."""
    from server.demo.run import DemoOptions, run_demo

    parser = argparse.ArgumentParser(
        prog=prog, description="Two simulated stations photograph the digital twin's moving slope; the server "
        "ingests, pairs and processes every epoch, and mails the alert when the lobe moves.")
    parser.add_argument("--out", type=Path, default=Path("slopewatch-demo"),
                        help="folder for everything the demo writes (default ./slopewatch-demo)")
    parser.add_argument("--epochs", type=int, default=5, help="capture epochs, the first is the reference (>= 3)")
    parser.add_argument("--scale", type=float, default=0.25,
                        help="picture scale: 1.0 = 21 MP, 0.25 = 1404 x 936 px (default)")
    parser.add_argument("--period-s", type=float, default=None,
                        help="seconds between capture instants (default: long enough to process an epoch)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed of the digital twin")
    parser.add_argument("--timeout-s", type=float, default=900.0, help="give up after this long, seconds")
    parser.add_argument("--serve", action="store_true",
                        help="after the run, keep serving the web pages and the API on the demo's data until Ctrl-C")
    args = parser.parse_args(list(argv))
    options = DemoOptions(out=args.out, epochs=args.epochs, scale=args.scale, period_s=args.period_s,
                          seed=args.seed, timeout_s=args.timeout_s, serve=args.serve)
    return run_demo(options)
