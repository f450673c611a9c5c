"""`slopewatch twin render`: write a twin folder (site.toml, pictures + sidecars, truth) for a scenario."""

from __future__ import annotations

import argparse
import sys

from shared.clitools import print_json
from shared.errors import SlopewatchError

NAME = "render"
HELP = "render a digital-twin scenario: site.toml, epochs/NNN/{left,right}.jpg(+.json), truth/NNN.{npz,json}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Command-line options."""
    parser.add_argument("--out", required=True, help="output folder (must not exist or be empty)")
    parser.add_argument("--epochs", type=int, default=4, help="number of epochs (default 4)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    parser.add_argument("--scale", type=float, default=0.25, help="image scale, 1.0 = 5616 x 3744 (default 0.25)")
    parser.add_argument("--scenario", default="saxe", help="saxe (default), stable, fog, snow or jump")
    parser.add_argument("--layout", default="saxe",
                        help="scene layout: saxe (default, seed 002's stations) or flank (README: Layouts)")
    parser.add_argument("--inclination-deg", type=float, default=None, help="slope inclination, 30-60 deg")
    parser.add_argument("--time-jitter-s", type=float, default=None, help="max camera time offset, seconds")
    parser.add_argument("--light", choices=["noon", "morning", "afternoon", "alternating"], default=None,
                        help="sun position: noon (default), morning, afternoon, or alternating by epoch")
    parser.add_argument("--workers", type=int, default=2, help="threads, one camera each (default 2)")
    parser.add_argument("--interval-h", type=float, default=None, help="hours between epochs (default 24)")


def run(args: argparse.Namespace) -> int:
    """Render the scenario and print a JSON summary."""
    from pydantic import ValidationError

    from shared.twin.config import LAYOUTS, SCENARIOS, scenario_config

    if args.scenario not in SCENARIOS:
        raise SlopewatchError(f"--scenario '{args.scenario}': expected one of {', '.join(SCENARIOS)}")
    if args.layout not in LAYOUTS:
        raise SlopewatchError(f"--layout '{args.layout}': expected one of {', '.join(LAYOUTS)}")
    if not 1 <= args.epochs <= 9999:
        raise SlopewatchError(f"--epochs {args.epochs}: expected 1..9999")
    if not 0.01 <= args.scale <= 1.0:
        raise SlopewatchError(f"--scale {args.scale}: expected 0.01..1.0")
    if args.scenario == "jump" and args.epochs < 2:
        raise SlopewatchError(f"--epochs {args.epochs}: scenario 'jump' needs at least 2 (the jump is at epoch N // 2)")
    if args.seed < 0:
        raise SlopewatchError(f"--seed {args.seed}: expected a non-negative integer")
    try:
        cfg = scenario_config(args.scenario, seed=args.seed, epochs=args.epochs, scale=args.scale,
                              layout=args.layout)
        if args.inclination_deg is not None:
            cfg.inclination_deg = args.inclination_deg
        if args.time_jitter_s is not None:
            cfg.time_jitter_s = args.time_jitter_s
        if args.interval_h is not None:
            cfg.interval_h = args.interval_h
        if args.light is not None:
            cfg.light = args.light
    except ValidationError as exc:
        first = exc.errors()[0]
        option = str(first["loc"][0]).replace("_", "-")
        raise SlopewatchError(f"--{option} {first.get('input')!r}: {first['msg']}") from None

    from shared.twin.api import render_scene

    def progress(index: int, seconds: float) -> None:
        print(f"epoch {index:03d} rendered in {seconds:.2f} s", file=sys.stderr)

    try:
        summary = render_scene(cfg, args.out, progress=progress, workers=max(1, args.workers))
    except ValueError as exc:
        raise SlopewatchError(f"cannot render the scene: {exc}") from None
    print_json({**summary.as_json(), "scenario": cfg.scenario, "layout": cfg.layout, "seed": cfg.seed,
                "scale": cfg.scale})
    return 0
