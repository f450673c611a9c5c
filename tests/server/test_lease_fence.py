"""The lease fence: a worker that lost its job's lease mid-stage commits nothing; one result set per epoch."""

from __future__ import annotations

import hashlib
import threading
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import select, update

from server.context import ServerContext, now_utc
from server.db.models import Job, Product, SeriesValue, StageRun
from server.db.session import transaction
from server.ingest.watcher import InboxWatcher
from server.pairing import pair_pending
from server.processing.queue import LeaseLost, claim, fence
from server.processing.stages import EpochContext, ProductOut, SeriesOut, StageResult, register_stage
from server.processing.worker import claim_next, process_available, product_dir, run_job
from shared.fsutil import atomic_write_text
from tests.server.factory import T0, make_server, upload_pair

GATE = threading.Event()
ENTERED = threading.Event()


def attempt_marked(ctx: EpochContext) -> StageResult:
    """Writes a product and a series value that say which attempt made them; attempt 1 waits at the gate."""
    if ctx.attempt == 1:
        ENTERED.set()
        assert GATE.wait(30), "the test never opened the gate"
    (ctx.product_dir / "marked").mkdir(parents=True, exist_ok=True)
    path = ctx.product_dir / "marked" / "result.json"
    atomic_write_text(path, f'{{"format_version": 1, "attempt": {ctx.attempt}}}')
    return StageResult(qc={"attempt": ctx.attempt}, products=[ProductOut("result.json", path, "json")],
                       series=[SeriesOut("p1", 0.01 * ctx.attempt, zone="lobe")])


register_stage("test_attempt_marked", attempt_marked, replace=True)


def _server(tmp_path: Path, db_url: str) -> ServerContext:
    ctx = make_server(tmp_path, db_url, processing={"stages": ["verify", "test_attempt_marked"], "lease_s": 60.0,
                                                    "heartbeat_s": 0.05, "worker_timeout_s": 60.0})
    upload_pair(ctx, T0, 0)
    InboxWatcher(ctx).run_once()
    assert len(pair_pending(ctx)) == 1
    return ctx


def test_a_worker_that_lost_its_lease_mid_stage_commits_nothing(tmp_path: Path, db_url: str) -> None:
    GATE.clear()
    ENTERED.clear()
    ctx = _server(tmp_path, db_url)
    job = claim_next(ctx, "paused:1")
    assert job is not None and job.lease_token is not None
    outcome: list[str] = []
    late = threading.Thread(target=lambda: outcome.append(run_job(ctx, job, "paused:1")))
    late.start()
    try:
        assert ENTERED.wait(30)
        with transaction(ctx.sessions) as s:  # the paused worker's lease runs out and another worker takes over
            s.execute(update(Job).where(Job.id == job.id).values(lease_until=now_utc() - timedelta(seconds=1)))
        assert process_available(ctx, worker="other:2") == ["done"]
    finally:
        GATE.set()
        late.join(30)
    assert outcome == ["lost"]
    folder = product_dir(ctx, job.epoch_id)
    with ctx.sessions() as s:
        product = s.scalars(select(Product).where(Product.name == "result.json")).one()
        series = s.scalars(select(SeriesValue)).all()
        runs = {(r.attempt, r.status) for r in s.scalars(select(StageRun).where(
            StageRun.stage == "test_attempt_marked")).all()}
        j = s.get(Job, job.id)
        assert j is not None and (j.state, j.worker, j.attempts) == ("done", "other:2", 2)
    assert ctx.paths.resolve(product.path) == folder / "marked" / "result.json"
    assert (folder / "marked" / "result.json").read_text() == '{"format_version": 1, "attempt": 2}'
    assert product.sha256 == hashlib.sha256((folder / "marked" / "result.json").read_bytes()).hexdigest()
    assert [(v.point_id, v.displacement_m) for v in series] == [("p1", 0.02)]
    assert runs == {(1, "refused"), (2, "done")}
    assert sorted(p.name for p in folder.iterdir()) == ["marked", "preview_left.png", "preview_right.png"]
    assert [p.name for p in ctx.paths.products.iterdir()] == [folder.name], "an attempt folder was left"
    ctx.close()


def test_the_fence_refuses_a_stale_token_and_an_expired_lease(tmp_path: Path, db_url: str) -> None:
    ctx = _server(tmp_path, db_url)
    now = now_utc()
    with transaction(ctx.sessions) as s:
        first = claim(s, "a:1", now, 10.0)
        assert first is not None and first.lease_token is not None
        token = first.lease_token
    with transaction(ctx.sessions) as s:
        fence(s, first.id, token, now + timedelta(seconds=9))
    with pytest.raises(LeaseLost), transaction(ctx.sessions) as s:
        fence(s, first.id, token, now + timedelta(seconds=11))
    with transaction(ctx.sessions) as s:
        second = claim(s, "b:2", now + timedelta(seconds=11), 10.0)
        assert second is not None and second.lease_token not in (None, token)
    with pytest.raises(LeaseLost), transaction(ctx.sessions) as s:
        fence(s, first.id, token, now + timedelta(seconds=12))
    ctx.close()


def test_a_rerun_replaces_the_product_set_and_series_rows(tmp_path: Path, db_url: str) -> None:
    GATE.set()
    ctx = _server(tmp_path, db_url)
    assert process_available(ctx) == ["done"]
    from server.db.models import Epoch
    from server.processing.queue import enqueue
    with transaction(ctx.sessions) as s:
        epoch = s.scalars(select(Epoch)).one()
        enqueue(s, epoch, now_utc(), fresh=True)
    assert process_available(ctx) == ["done"]
    with ctx.sessions() as s:
        assert sorted(p.name for p in s.scalars(select(Product)).all()) == [
            "preview_left.png", "preview_right.png", "result.json"]
        assert len(s.scalars(select(SeriesValue)).all()) == 1
    ctx.close()
