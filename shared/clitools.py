"""Small helpers the command groups share: subcommand discovery and JSON output."""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys
from collections.abc import Sequence
from types import ModuleType
from typing import Any


def discover_commands(package: str) -> list[ModuleType]:
    """Import every command module in a package; each defines NAME, HELP, add_arguments(parser), run(args)."""
    pkg = importlib.import_module(package)
    modules = []
    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda i: i.name):
        if not info.name.startswith("_"):
            modules.append(importlib.import_module(f"{package}.{info.name}"))
    return modules


def run_commands(package: str, description: str, argv: Sequence[str], prog: str) -> int:
    """Build a parser from the command modules of a package, parse argv and run the chosen command."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    handlers = {}
    for module in discover_commands(package):
        described = getattr(module, "DESCRIPTION", None)  # a longer text with examples, laid out as written
        cmd = sub.add_parser(module.NAME, help=module.HELP, description=described or module.HELP,
                             formatter_class=argparse.RawDescriptionHelpFormatter if described else
                             argparse.HelpFormatter)
        module.add_arguments(cmd)
        handlers[module.NAME] = module.run
    args = parser.parse_args(list(argv))
    if args.command is None:
        parser.print_help()
        return 2
    code: int = handlers[args.command](args)
    return code


def print_json(obj: Any) -> None:
    """Print one JSON object on stdout."""
    json.dump(obj, sys.stdout, indent=2, sort_keys=False, allow_nan=False)
    sys.stdout.write("\n")
