"""Issue #27's acceptance test: an archive batch over 3 Celery workers, real RabbitMQ and real PostgreSQL.

40 archive epochs, workers with distinct host names; one is killed (SIGKILL) mid-stage, one paused (SIGSTOP)
past its lease and resumed; a live epoch arrives during the batch. Every epoch ends with exactly one product
set and one set of series rows equal to a single worker's, the late commit is refused, the batch sends no
alert mail, the live epoch finishes before the batch's last, and the progress never goes down to end at 40/40.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
from contextlib import ExitStack
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select

from server.alerts.engine import evaluate
from server.context import ServerContext
from server.db.models import Batch, Epoch, Job, Notification, Product, SeriesValue, StageRun, Worker
from server.ingest.watcher import InboxWatcher
from server.pairing import pair_pending
from server.processing.worker import process_available, product_dir
from shared.fsutil import sha256_file
from tests.server.celery_peer import CLI, ROOT, celery_processing, private_queue, start_worker, stop_workers, wait_for
from tests.server.factory import T0, make_server, upload_pair

STAGES = ["verify", "tests.server.celery_stages:marked"]
MARKED = STAGES[1]
RULES = [{"name": "p1_disp", "quantity": "displacement", "point": "p1", "attention": 0.005, "alert": 0.01,
          "alarm": 0.05, "confirm_epochs": 2}]
ARCHIVE = 40
HOSTS = ("node-a", "node-b", "node-c")


def _results(ctx: ServerContext) -> tuple[dict[tuple[int, str], str], list[tuple[int, str, float]]]:
    with ctx.sessions() as s:
        products = {(p.epoch_id, p.name): p.sha256 for p in s.scalars(select(Product)).all()}
        series = sorted((v.epoch_id, v.point_id, v.displacement_m) for v in s.scalars(select(SeriesValue)).all())
    return products, series


def _holder(ctx: ServerContext, host: str) -> tuple[int, int, Any] | None:
    """(pid, epoch, heartbeat time) of the pool process on host running the marked stage now, if any."""
    with ctx.sessions() as s:
        rows = s.execute(select(Job.worker, Job.epoch_id, Worker.seen_at).join(Worker, Worker.name == Job.worker)
                         .join(StageRun, (StageRun.epoch_id == Job.epoch_id) & (StageRun.status == "running")
                               & (StageRun.stage == MARKED))
                         .where(Job.state == "running", Worker.host == host)).all()
    if not rows:
        return None
    name, epoch_id, seen = rows[0]
    return int(name.rpartition(":")[2]), epoch_id, seen


@pytest.mark.postgres
def test_an_archive_batch_over_three_celery_workers_survives_a_kill_and_a_pause(tmp_path: Path,
                                                                               pg_url: str) -> None:
    with private_queue() as queue, ExitStack() as closing:
        ctx = make_server(tmp_path, pg_url, processing=celery_processing(
            queue, stages=STAGES, heartbeat_s=0.25, worker_timeout_s=2.0, lease_s=3.0, stage_timeout_s=60.0),
            alerts={"rules": RULES, "recipients": ["hazard@example.org"]})
        closing.callback(ctx.close)  # also when an assertion fails: no connection left for a later test's GC
        for i in range(ARCHIVE + 1):  # the reference and 40 archive epochs, 6 h apart
            upload_pair(ctx, T0 + timedelta(hours=6 * i), i)
        InboxWatcher(ctx).run_once()
        assert len(pair_pending(ctx)) == ARCHIVE + 1
        assert process_available(ctx, worker="single:1") == ["done"] * (ARCHIVE + 1)  # the single-worker run
        evaluate(ctx, health=False)
        single_products, single_series = _results(ctx)
        with ctx.sessions() as s:
            notifications_before = s.scalar(select(func.count()).select_from(Notification))

        env = {"SW_STAGE_SLEEP": "0.5"}
        workers = [start_worker(ctx.config_path, host, env) for host in HOSTS]  # type: ignore[arg-type]
        watcher: subprocess.Popen[bytes] | None = None
        progress_log = tmp_path / "progress.jsonl"
        try:
            def registered() -> bool:
                with ctx.sessions() as s:
                    return {w.host for w in s.scalars(select(Worker).where(Worker.executor == "celery"))} \
                        == set(HOSTS)
            wait_for(registered, 30, "3 Celery workers up")
            with open(progress_log, "wb") as out, open(tmp_path / "reprocess.stderr", "wb") as err:
                watcher = subprocess.Popen(
                    [*CLI, "reprocess", "--config", str(ctx.config_path), "--from", T0.strftime("%Y-%m-%d"),
                     "--to", (T0 + timedelta(days=30)).strftime("%Y-%m-%d"), "--json", "--interval-s", "0.1"],
                    env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=out, stderr=err)

            # SIGKILL node-a's pool process in the middle of a stage
            wait_for(lambda: _holder(ctx, "node-a") is not None, 30, "node-a running a stage")
            killed = _holder(ctx, "node-a")
            assert killed is not None
            os.kill(killed[0], signal.SIGKILL)

            # a live epoch arrives during the batch
            upload_pair(ctx, T0 + timedelta(days=30), 500)
            InboxWatcher(ctx).run_once()
            live = pair_pending(ctx)
            assert len(live) == 1

            # SIGSTOP node-b's pool process mid-stage, just after a heartbeat (not inside one of its
            # transactions), until another worker has retaken and finished its epoch; then SIGCONT
            wait_for(lambda: _holder(ctx, "node-b") is not None, 30, "node-b running a stage")
            first = _holder(ctx, "node-b")
            assert first is not None
            wait_for(lambda: (h := _holder(ctx, "node-b")) is not None and h[2] != first[2], 5, "a heartbeat",
                     poll_s=0.005)
            paused = _holder(ctx, "node-b")
            assert paused is not None
            os.kill(paused[0], signal.SIGSTOP)
            try:
                def retaken() -> bool:
                    with ctx.sessions() as s:
                        job = s.scalar(select(Job).where(Job.epoch_id == paused[1]))
                        return job is not None and job.state == "done" and \
                            not str(job.worker).endswith(f":{paused[0]}")
                wait_for(retaken, 30, "the paused worker's epoch retaken by another worker")
            finally:
                os.kill(paused[0], signal.SIGCONT)

            watcher.wait(timeout=90)
            assert watcher.returncode == 0, (tmp_path / "reprocess.stderr").read_text()[-3000:]
            wait_for(lambda: "commit_refused" in (tmp_path / "worker-node-b.stderr").read_text(), 15,
                     "the resumed worker's commit refused")
        finally:
            stop_workers(workers)
            if watcher is not None and watcher.poll() is None:
                watcher.kill()
                watcher.wait()

        lines = [json.loads(line) for line in progress_log.read_text().splitlines()]
        progress = [doc["finished_epochs"] for doc in lines if "finished_epochs" in doc]
        assert progress == sorted(progress), f"progress went down: {progress}"
        assert (lines[-1]["finished_epochs"], lines[-1]["total"], lines[-1]["done"]) == (ARCHIVE, ARCHIVE, ARCHIVE)
        assert "no alert mail sent" in lines[-1]["summary"]

        products, series = _results(ctx)
        live_keys = {k for k in products if k[0] == live[0]}
        assert {k: v for k, v in products.items() if k[0] != live[0]} == single_products, "results differ"
        assert [v for v in series if v[0] != live[0]] == single_series, "series differ"
        with ctx.sessions() as s:
            batch = s.scalars(select(Batch)).one()
            batch_epochs = s.scalars(select(Epoch).join(Job, Job.epoch_id == Epoch.id)
                                     .where(Job.batch_id == batch.id)).all()
            assert len(batch_epochs) == ARCHIVE and {e.state for e in batch_epochs} == {"done"}
            live_epoch = s.get(Epoch, live[0])
            assert live_epoch is not None and live_epoch.state == "done" and live_epoch.processed_at is not None
            assert live_epoch.processed_at < max(e.processed_at for e in batch_epochs if e.processed_at)
            per_epoch = dict(s.execute(select(Product.epoch_id, func.count()).group_by(Product.epoch_id)).all())
            assert set(per_epoch.values()) == {3} and len(per_epoch) == ARCHIVE + 2
            assert len(live_keys) == 3
            points = dict(s.execute(select(SeriesValue.epoch_id, func.count()).group_by(SeriesValue.epoch_id)).all())
            assert set(points.values()) == {2} and len(points) == ARCHIVE + 2
            refused = s.scalars(select(StageRun).where(StageRun.status == "refused")).all()
            assert [(r.epoch_id, r.stage) for r in refused] == [(paused[1], MARKED)]
            abandoned = s.scalars(select(StageRun).where(StageRun.status == "abandoned")).all()
            assert killed[1] in {r.epoch_id for r in abandoned}, "the killed worker's stage was not retaken"
            hosts = {w.host for w in s.scalars(select(Worker).where(Worker.executor == "celery"))}
            assert hosts == set(HOSTS)
            workers_used = {j.worker.partition(":")[0] for j in s.scalars(select(Job).where(
                Job.batch_id == batch.id)).all() if j.worker}
            assert len(workers_used) >= 2
            awaiting_rules = {e.id for e in s.scalars(select(Epoch).where(Epoch.alerts_done.is_(False)))}
            assert awaiting_rules == {live[0]}, "a reprocessed epoch would be evaluated by the alert rules"
            assert s.scalar(select(func.count()).select_from(Notification)) == notifications_before
        for epoch_id in {k[0] for k in products}:
            folder = product_dir(ctx, epoch_id)
            assert sorted(p.name for p in folder.iterdir()) == ["marked", "preview_left.png", "preview_right.png"]
            assert sha256_file(folder / "marked" / "result.json") == products[(epoch_id, "result.json")]
        assert sorted(p.name for p in ctx.paths.products.iterdir()) == sorted(
            f"epoch-{k:06d}" for k in {k[0] for k in products}), "an attempt folder was left behind"
