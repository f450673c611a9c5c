"""`slopewatch server status`: counts of captures, epochs, jobs, quarantine and alerts."""

from __future__ import annotations

import argparse
from typing import Any

from sqlalchemy import func, select

from server.commands.server._common import add_config, open_ctx
from server.db.models import Alert, Batch, Capture, Epoch, Job, Notification, Quarantined
from server.ingest.status import read_status
from server.processing.batches import progress
from server.reference import comparison_state
from shared.clitools import print_json

NAME = "status"
HELP = ("print counts of captures, epochs by state, jobs, quarantined inputs, active alerts, unsent mail and "
        "inputs ingest could not handle, the reference epoch and, when nothing can be compared yet, why, and "
        "the progress of reprocessing batches still running")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of status."""
    add_config(parser)


def run(args: argparse.Namespace) -> int:
    """Print the counts."""
    ctx = open_ctx(args)
    try:
        with ctx.sessions() as s:
            out: dict[str, Any] = {
                "captures": s.scalar(select(func.count()).select_from(Capture)),
                "epochs": dict(s.execute(select(Epoch.state, func.count()).group_by(Epoch.state)).all()),
                "jobs": dict(s.execute(select(Job.state, func.count()).group_by(Job.state)).all()),
                "quarantined": s.scalar(select(func.count()).select_from(Quarantined)),
                "active_alerts": s.scalar(select(func.count()).select_from(Alert).where(Alert.active.is_(True))),
                "unsent_mail": s.scalar(select(func.count()).select_from(Notification)
                                        .where(Notification.sent_at.is_(None))),
            }
            running = s.scalars(select(Batch.id).where(Batch.state != "finished").order_by(Batch.id)).all()
            finished = s.scalar(select(func.count()).select_from(Batch).where(Batch.state == "finished"))
        # counted as `reprocess --watch` counts them (a batch found with nothing left is closed, with its summary)
        out["batches"] = {"running": [progress(ctx, b).as_dict() for b in running], "finished": finished}
        out["comparison"] = comparison_state(ctx)
        ingest = read_status(ctx.paths.data_dir) or {}
        out["ingest_problems"] = int(ingest.get("problem_count", 0))  # inputs left in the inbox, retried
    finally:
        ctx.close()
    print_json(out)
    return 0
