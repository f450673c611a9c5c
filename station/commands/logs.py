"""`slopewatch station logs`: the daemon's log lines (state_dir/daemon.log), recent, since a time, or followed."""

from __future__ import annotations

import argparse
import collections
import re
import sys
import time
from collections.abc import Iterable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

from shared.errors import SlopewatchError
from station.commands._common import add_config, load_read_only, warn
from station.control import access_needed

NAME = "logs"
HELP = "print the daemon's log lines (key=value, one event per line, times in UTC)"
DESCRIPTION = """\
Print the daemon's log (state_dir/daemon.log and its rotated copies), one event per line with its UTC
time. Works while station.toml is invalid. Under systemd the same lines are in
`journalctl -u slopewatch-station`.

examples:
  slopewatch station logs                       # the last 50 lines
  slopewatch station logs -n 200 --grep upload_failed
  slopewatch station logs --since 2h            # the last two hours (also 30m, 45s, 1d)
  slopewatch station logs --since "2026-05-01 08:00"   # UTC
  slopewatch station logs --follow              # keep printing new lines; Ctrl-C to stop
"""

_TIME = re.compile(r"^time=(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d)")
_AGO = re.compile(r"^(\d+(?:\.\d+)?)\s*([smhd])$")
_UNIT_S = {"s": 1, "m": 60, "h": 3600, "d": 86400}


def parse_since(text: str, now: datetime | None = None) -> datetime:
    """'2h', '30m', '45s', '1d' ago, or a UTC time 'YYYY-MM-DD[ HH:MM[:SS]]'; SlopewatchError otherwise."""
    now = now or datetime.now(UTC)
    ago = _AGO.match(text.strip())
    if ago:
        return now - timedelta(seconds=float(ago.group(1)) * _UNIT_S[ago.group(2)])
    try:
        when = datetime.fromisoformat(text.strip().replace("Z", "+00:00"))
    except ValueError:
        raise SlopewatchError(f"--since {text!r}: expected an age like 2h, 30m, 1d or a UTC time like "
                              "'2026-05-01 08:00'") from None
    return when.replace(tzinfo=UTC) if when.tzinfo is None else when.astimezone(UTC)


def line_time(line: str) -> datetime | None:
    """The UTC time a daemon log line starts with (the daemon's file log writes UTC), or None."""
    match = _TIME.match(line)
    return datetime.fromisoformat(match.group(1)).replace(tzinfo=UTC) if match else None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options."""
    add_config(parser)
    parser.add_argument("-n", "--lines", type=int, default=50, help="how many lines (default 50; all with --since)")
    parser.add_argument("--grep", default=None, metavar="TEXT", help="only lines containing TEXT")
    parser.add_argument("--since", default=None, metavar="WHEN",
                        help="only lines from WHEN on: an age (30m, 2h, 1d) or a UTC time ('2026-05-01 08:00')")
    parser.add_argument("-f", "--follow", action="store_true", help="keep printing new lines as they come")


def _files(log: Path) -> list[Path]:
    rotated = sorted((p for p in log.parent.glob(log.name + ".*") if p.suffix[1:].isdigit()),
                     key=lambda p: -int(p.suffix[1:]))
    return [*rotated, log]


def _lines(paths: Iterable[Path]) -> Iterator[str]:
    for path in paths:
        try:
            with open(path, encoding="utf-8", errors="replace") as handle:
                yield from handle
        except FileNotFoundError:
            continue


def run(args: argparse.Namespace) -> int:
    """Print the selected lines; with --follow keep reading the file as the daemon writes it."""
    view = load_read_only(args, need_status=False)
    warn(view)
    log = view.paths.log
    if args.lines <= 0:
        raise SlopewatchError(f"--lines must be positive, got {args.lines}")
    since = parse_since(args.since) if args.since else None
    if not log.exists() and not args.follow:
        raise SlopewatchError(f"no daemon log at {log} (has the daemon run? under systemd see journalctl)")

    def wanted(line: str) -> bool:
        if args.grep is not None and args.grep not in line:
            return False
        if since is not None:
            when = line_time(line)
            return when is not None and when >= since
        return True

    picked = (line for line in _lines(_files(log) if since else [log]) if wanted(line))
    try:
        if since is not None:
            sys.stdout.writelines(picked)
        else:
            sys.stdout.writelines(collections.deque(picked, maxlen=args.lines))
    except PermissionError:
        raise SlopewatchError(f"no permission to read {log}; {access_needed(log, 'logs')} "
                              "(or `journalctl -u slopewatch-station`)") from None
    sys.stdout.flush()
    if args.follow:
        _follow(log, wanted)
    return 0


def _follow(log: Path, wanted: object) -> None:
    """Print lines appended to the log from its current end; reopen it after a rotation."""
    check = wanted if callable(wanted) else (lambda line: True)
    handle = None
    inode = None
    try:
        while True:
            if handle is None and log.exists():
                handle = open(log, encoding="utf-8", errors="replace")  # noqa: SIM115 - kept open while following
                inode = log.stat().st_ino
                handle.seek(0, 2)
            line = handle.readline() if handle is not None else ""
            if line:
                if check(line):
                    sys.stdout.write(line)
                    sys.stdout.flush()
                continue
            try:
                rotated = log.stat().st_ino != inode
            except FileNotFoundError:
                rotated = True
            if rotated and handle is not None:
                handle.close()
                handle = None
                inode = None
                if log.exists():  # the new file from its start
                    handle = open(log, encoding="utf-8", errors="replace")  # noqa: SIM115
                    inode = log.stat().st_ino
                continue
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        if handle is not None:
            handle.close()
