"""`server reprocess`: a batch behind live epochs, progress from database counts, no alert mail for history."""

from __future__ import annotations

import json
import subprocess
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from sqlalchemy import func, select, update

from server.alerts.engine import evaluate
from server.context import ServerContext, now_utc
from server.db.models import Epoch, Job, Notification, SeriesValue, StageRun, Worker
from server.db.session import transaction
from server.ingest.watcher import InboxWatcher
from server.pairing import pair_pending
from server.processing.batches import create_batch, parse_when, progress, rerun_stages
from server.processing.worker import claim_next, process_available, run_job
from shared.errors import SlopewatchError
from tests.server.celery_peer import CLI, ROOT, wait_for
from tests.server.factory import T0, make_server, upload_pair

STAGES = ["verify", "tests.server.celery_stages:marked"]
RULES = [{"name": "p1_disp", "quantity": "displacement", "point": "p1", "attention": 0.005, "alert": 0.01,
          "alarm": 0.05, "confirm_epochs": 2}]


def _server(tmp_path: Path, db_url: str, n: int) -> ServerContext:
    ctx = make_server(tmp_path, db_url, processing={"stages": STAGES},
                      alerts={"rules": RULES, "recipients": ["hazard@example.org"]})
    for i in range(n):
        upload_pair(ctx, T0 + timedelta(hours=6 * i), i)
    InboxWatcher(ctx).run_once()
    assert len(pair_pending(ctx)) == n
    return ctx


def test_dates_and_stages_are_checked() -> None:
    assert parse_when("2026-05-01", "--from") == datetime(2026, 5, 1, tzinfo=UTC)
    assert parse_when("2026-05-01", "--to", end_of_day=True) == datetime(2026, 5, 2, tzinfo=UTC)
    assert parse_when("2026-05-01T06:00:00Z", "--to") == datetime(2026, 5, 1, 6, tzinfo=UTC)
    with pytest.raises(SlopewatchError, match=r"--from '1 May': expected a date YYYY-MM-DD"):
        parse_when("1 May", "--from")
    assert rerun_stages(["verify", "stabilise", "surface", "change"], ["surface"]) == ["surface", "change"]
    assert rerun_stages(["verify", "change"], None) == ["verify", "change"]
    with pytest.raises(SlopewatchError, match=r"--stages matcher: not among processing\.stages"):
        rerun_stages(["verify", "change"], ["matcher"])


def test_a_batch_goes_behind_live_epochs_and_sends_no_alert_mail(tmp_path: Path, db_url: str) -> None:
    ctx = _server(tmp_path, db_url, 6)
    assert process_available(ctx) == ["done"] * 6  # processed once, alert rules not evaluated yet
    batch = create_batch(ctx, T0 - timedelta(hours=1), T0 + timedelta(days=2), [STAGES[1]])
    assert (batch.total, batch.stages, batch.skipped_reference) == (5, [STAGES[1]], 1)
    before = progress(ctx, batch.batch_id)
    assert (before.done, before.left, before.finished) == (0, 5, False)
    upload_pair(ctx, T0 + timedelta(days=3), 99)  # a live epoch arrives during the batch
    InboxWatcher(ctx).run_once()
    live = pair_pending(ctx)
    assert len(live) == 1
    job = claim_next(ctx, "w:1")
    assert job is not None and job.batch_id is None, "the live epoch is claimed before the archive batch"
    assert run_job(ctx, job, "w:1") == "done"
    counts = []
    while (job := claim_next(ctx, "w:1")) is not None:
        assert run_job(ctx, job, "w:1") == "done"
        counts.append(progress(ctx, batch.batch_id).finished_epochs)
    assert counts == [1, 2, 3, 4, 5]
    final = progress(ctx, batch.batch_id)
    assert (final.done, final.rejected, final.failed, final.left, final.finished) == (5, 0, 0, 0, True)
    assert final.summary is not None and "5 historical epochs reprocessed" in final.summary
    assert "no alert mail" in final.summary and "at p1" in final.summary
    with ctx.sessions() as s:
        runs = s.execute(select(StageRun.stage, StageRun.status, func.count())
                         .group_by(StageRun.stage, StageRun.status)).all()
        assert {(stage, status): n for stage, status, n in runs} == {
            ("verify", "done"): 7, (STAGES[1], "done"): 7, (STAGES[1], "superseded"): 5}, "only that stage re-ran"
        assert s.scalar(select(func.count()).select_from(SeriesValue)) == 2 * 7, "one set of series rows each"
        evaluated = {e.id: e.alerts_done for e in s.scalars(select(Epoch)).all()}
    # the reference (epoch 1, not in the batch) and the live epoch still await the alert rules; the batch's don't
    assert sorted(k for k, v in evaluated.items() if not v) == [1, live[0]]
    ctx.close()


def test_without_a_batch_the_same_epochs_would_raise_alerts(tmp_path: Path) -> None:
    """The control: the rules fire on these epochs when they are live, and stay silent when reprocessed."""
    counts = {}
    for reprocessed in (False, True):
        (tmp_path / str(reprocessed)).mkdir()
        ctx = _server(tmp_path / str(reprocessed), f"sqlite:///{tmp_path / f'{reprocessed}.db'}", 6)
        assert process_available(ctx) == ["done"] * 6
        if reprocessed:
            create_batch(ctx, T0 - timedelta(hours=1), T0 + timedelta(days=2))
            assert process_available(ctx) == ["done"] * 5
        evaluate(ctx, health=False)
        with ctx.sessions() as s:
            counts[reprocessed] = s.scalar(select(func.count()).select_from(Notification))
        ctx.close()
    assert counts[False] >= 1 and counts[True] == 0


def test_the_command_queues_detached_and_watch_reattaches(tmp_path: Path) -> None:
    ctx = _server(tmp_path, f"sqlite:///{tmp_path / 's.db'}", 4)
    assert process_available(ctx) == ["done"] * 4
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    config = str(ctx.config_path)
    bad = subprocess.run([*CLI, "reprocess", "--config", config, "--from", "2026-05-03", "--to", "2026-05-01"],
                         capture_output=True, text=True, env=env, timeout=60)
    assert bad.returncode == 1 and "must be after --from" in bad.stderr
    queued = subprocess.run([*CLI, "reprocess", "--config", config, "--from", T0.strftime("%Y-%m-%d"), "--to",
                             (T0 + timedelta(days=1)).strftime("%Y-%m-%d"), "--detach", "--json"],
                            capture_output=True, text=True, env=env, timeout=60)
    assert queued.returncode == 0, queued.stderr
    doc = json.loads(queued.stdout)
    assert (doc["queued"], doc["skipped_reference"]) == (3, 1)
    status = subprocess.run([*CLI, "status", "--config", config], capture_output=True, text=True, env=env,
                            timeout=60)
    assert status.returncode == 0, status.stderr
    (running,) = json.loads(status.stdout)["batches"]["running"]  # an operator sees the batch in server status
    assert (running["batch_id"], running["total"], running["left"], running["finished"]) == (doc["batch_id"], 3, 3,
                                                                                              False)
    with transaction(ctx.sessions) as s:  # the worker process_available recorded above stopped long ago
        s.execute(update(Worker).values(seen_at=now_utc() - timedelta(hours=1)))
    err_path = tmp_path / "watch.stderr"
    with open(err_path, "w") as err:
        watching = subprocess.Popen([*CLI, "reprocess", "--config", config, "--watch", str(doc["batch_id"]),
                                     "--json", "--interval-s", "0.1"], stdout=subprocess.PIPE, stderr=err,
                                    text=True, env=env)
    wait_for(lambda: "no worker has been seen" in err_path.read_text(), 30, "the hint that no worker runs")
    assert process_available(ctx) == ["done"] * 3
    out, _ = watching.communicate(timeout=60)
    assert watching.returncode == 0, err_path.read_text()
    last = json.loads(out.splitlines()[-1])
    assert (last["finished_epochs"], last["total"], last["left"], last["finished"]) == (3, 3, 0, True)
    with ctx.sessions() as s:
        assert {j.state for j in s.scalars(select(Job)).all()} == {"done"}
    human = subprocess.run([*CLI, "reprocess", "--config", config, "--watch", str(doc["batch_id"])],
                           capture_output=True, text=True, env=env, timeout=60)
    assert human.returncode == 0 and "3/3" in human.stdout and "no alert mail sent" in human.stdout
    after = json.loads(subprocess.run([*CLI, "status", "--config", config], capture_output=True, text=True, env=env,
                                      timeout=60).stdout)["batches"]
    assert after == {"running": [], "finished": 1}
    ctx.close()
