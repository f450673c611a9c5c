"""The `slopewatch` command: a thin dispatcher that imports a group only when it is asked for."""

from __future__ import annotations

import contextlib
import importlib
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass

from shared import __version__
from shared.errors import SlopewatchError


@dataclass(frozen=True)
class Group:
    """A command group: where its code lives and which extra it needs."""

    module: str
    extra: str
    summary: str


GROUPS: dict[str, Group] = {
    "station": Group("station.cli", "station", "run and operate a camera station (on the box)"),
    "server": Group("server.commands.server", "server", "run and operate the control-centre server"),
    "pipeline": Group("server.commands.pipeline", "server", "photogrammetric stages on files: stabilise, match, ..."),
    "twin": Group("shared.twin.cli", "twin", "render the digital twin: synthetic stations with exact truth"),
    "demo": Group("server.demo", "server,station,twin", "run the whole system end to end on this machine"),
}

THIRD_PARTY_HINT = {
    "gphoto2", "paramiko", "serial", "apscheduler", "numpy", "scipy", "cv2", "fastapi", "uvicorn",
    "sqlalchemy", "alembic", "rasterio", "laspy", "matplotlib", "aiosmtpd", "psycopg", "tomli_w", "starlette",
}


def _usage() -> str:
    width = max(len(name) for name in GROUPS)
    lines = [f"usage: slopewatch GROUP ...   (version {__version__})", "", "groups:"]
    lines += [f"  {name:<{width}}  {group.summary}" for name, group in GROUPS.items()]
    lines += ["", "`slopewatch GROUP --help` shows a group's commands."]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; a reader that stops early (`| head`) ends it quietly."""
    try:
        code = _dispatch(list(sys.argv[1:] if argv is None else argv))
        sys.stdout.flush()
    except BrokenPipeError:
        # the reader is gone: point stdout at /dev/null so the interpreter's final flush stays quiet
        with contextlib.suppress(OSError, ValueError, AttributeError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        return 0
    return code


def _dispatch(args: list[str]) -> int:
    """Run one group's command."""
    if not args or args[0] in {"-h", "--help", "help"}:
        print(_usage())
        return 0
    if args[0] == "--version":
        print(f"slopewatch {__version__}")
        return 0
    name = args[0]
    group = GROUPS.get(name)
    if group is None:
        print(f"slopewatch: unknown group '{name}'; expected one of: {', '.join(GROUPS)}", file=sys.stderr)
        return 2
    try:
        module = importlib.import_module(group.module)
    except ModuleNotFoundError as exc:
        missing = (exc.name or "").split(".")[0]
        if missing in THIRD_PARTY_HINT:
            extras = ",".join(group.extra.split(","))
            print(
                f"slopewatch {name}: the Python module '{missing}' is not installed; "
                f"install the extra: pip install 'slopewatch[{extras}]'",
                file=sys.stderr,
            )
            return 2
        raise
    try:
        code: int = module.main(args[1:], prog=f"slopewatch {name}")
    except SlopewatchError as exc:
        print(f"slopewatch {name}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
