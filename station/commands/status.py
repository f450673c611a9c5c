"""`slopewatch station status`: a short summary (or the full JSON document) of the station's state."""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path
from typing import Any

from shared.clitools import print_json
from station.commands._common import ReadOnlyView, add_config, load_read_only
from station.spool import Spool
from station.summary import summary

NAME = "status"
HELP = "show the station's state: last shot, queue, upload progress, clock, sensors, modem"
DESCRIPTION = """\
Show the station's state from the daemon's status file (also when the daemon is down, and when
station.toml is invalid: the file on disk is then named as invalid and the daemon's own configuration
is used). By default a short summary for a slow link: sizes in MB, times in UTC. --json prints the
full status document.

examples:
  slopewatch station status
  slopewatch station status --json
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options."""
    add_config(parser)
    parser.add_argument("--json", action="store_true", help="print the full status document as JSON")


def run(args: argparse.Namespace) -> int:
    """Print the daemon's last status with a live queue count; works when the daemon is down too."""
    from station.daemon import next_capture_utc

    view = load_read_only(args)
    status: dict[str, Any] = dict(view.status or {})
    spool = Spool(view.spool_dir, view.spool)
    usage = spool.usage()
    captures = spool.captures()
    status.update({
        "station_id": view.cfg.station_id if view.cfg else status.get("station_id"),
        "daemon_running": view.pid is not None,
        "pid": view.pid,
        "queue": {"count": usage.count, "bytes": usage.queued_bytes, "free_bytes": usage.free_bytes,
                  "quota_bytes": usage.quota_bytes, "fraction": round(usage.fraction, 4),
                  "quarantined": sum(1 for q in captures if spool.state(q.capture_id)["quarantined"]),
                  "orphans": sum(1 for p in spool.orphan_dir.glob("*") if not p.name.endswith(".damaged"))},
        "config_file": {"path": str(args.config), "valid": view.config_error is None, "error": view.config_error,
                        "same_as_daemon": _same_as_daemon(args.config, view)},
    })
    if view.pid is None:
        status["last_status_said_running"] = bool(status.get("running"))
        status["running"] = False  # a crash leaves running: true in the file
    if (view.pid is None or not status.get("next_capture_utc")) and view.cron:
        status["next_capture_utc"] = next_capture_utc(view.cron) if view.pid is None or view.cfg else \
            status.get("next_capture_utc")
    warning = view.warning()
    if warning is None and status["config_file"]["same_as_daemon"] is False:
        loaded = (view.running_config or {}).get("loaded_at_utc")
        warning = (f"{args.config} changed since the daemon loaded it at {loaded}; it runs the old one until "
                   "a reload (sudo systemctl reload slopewatch-station)")
    if args.json:
        if warning:
            print(f"warning: {warning.removeprefix('warning: ')}", file=sys.stderr)
        print_json(status)
    else:
        sys.stdout.write(summary(status, warning))
    return 0


def _same_as_daemon(config: str, view: ReadOnlyView) -> bool | None:
    """Whether the file on disk is the one the running daemon loaded (None when unknown)."""
    loaded = view.running_config
    if view.pid is None or not loaded or not loaded.get("file_sha256"):
        return None
    try:
        return bool(hashlib.sha256(Path(config).read_bytes()).hexdigest() == loaded["file_sha256"])
    except OSError:
        return None
