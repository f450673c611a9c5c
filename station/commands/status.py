"""`slopewatch station status`: last capture, queue, sensors, signal, clock offset, next capture."""

from __future__ import annotations

import argparse
from typing import Any

from shared.clitools import print_json
from station.commands._common import add_config, load
from station.control import daemon_pid, read_status
from station.spool import Spool

NAME = "status"
HELP = "show the station's state (JSON): last capture, queue, battery, temperatures, signal, clock, next capture"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options."""
    add_config(parser)


def run(args: argparse.Namespace) -> int:
    """Print the daemon's last status with a live queue count; works when the daemon is down too."""
    from station.daemon import next_capture_utc

    cfg, paths = load(args)
    pid = daemon_pid(paths)
    status: dict[str, Any] = read_status(paths) or {}
    spool = Spool(cfg.spool_dir, cfg.spool)
    usage = spool.usage()
    status.update({
        "station_id": cfg.station_id,
        "daemon_running": pid is not None,
        "pid": pid,
        "queue": {"count": usage.count, "bytes": usage.queued_bytes, "free_bytes": usage.free_bytes,
                  "quota_bytes": usage.quota_bytes, "fraction": round(usage.fraction, 4),
                  "quarantined": sum(1 for q in spool.captures() if spool.state(q.capture_id)["quarantined"]),
                  "orphans": sum(1 for _ in spool.orphan_dir.iterdir())},
    })
    if pid is None or not status.get("next_capture_utc"):
        status["next_capture_utc"] = next_capture_utc(cfg.schedule.capture_cron)
    print_json(status)
    return 0
