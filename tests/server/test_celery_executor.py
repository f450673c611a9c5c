"""executor = "celery": configuration checked at load, and a real Celery worker over the real RabbitMQ."""

from __future__ import annotations

import subprocess
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import select

from server.context import ServerContext
from server.db.models import Job, Product, SeriesValue, Worker
from server.ingest.watcher import InboxWatcher
from server.pairing import pair_pending
from server.processing.dispatch import dispatch
from server.processing.worker import process_available
from shared.config import parse_config
from shared.config.server import ServerConfig
from shared.errors import SlopewatchError
from tests.server.celery_peer import CLI, ROOT, celery_processing, private_queue, start_worker, stop_workers, wait_for
from tests.server.factory import T0, make_server, upload_pair

STAGES = ["verify", "tests.server.celery_stages:marked"]
BASE: dict[str, Any] = {"data_dir": "/srv/sw", "site_file": "/srv/site.toml"}


@pytest.mark.parametrize(("processing", "expected"), [
    ({"executor": "celery"}, "executor = 'celery' needs broker_url"),
    ({"executor": "celery", "broker_url": "redis://u:pw@h:6379/0"}, "expected a rabbitmq url"),
    ({"broker_url": "amqp://guest:guest@h:5672//"}, "executor = 'local' does not use a broker"),
    ({"executor": "threads"}, "'local' or 'celery'"),
    ({"heartbeat_s": 30.0, "lease_s": 20.0}, "heartbeat_s (30) must be shorter than lease_s (20)"),
    ({"heartbeat_s": 30.0, "worker_timeout_s": 30.0}, "must be shorter than worker_timeout_s"),
    ({"executor": "celery", "broker_url": "amqp://h//", "broker_queue": "a queue"}, "processing.broker_queue"),
])
def test_the_executor_settings_are_checked_when_the_configuration_is_loaded(processing: dict[str, Any],
                                                                            expected: str) -> None:
    with pytest.raises(SlopewatchError) as err:
        parse_config({**BASE, "processing": processing}, ServerConfig, "server.toml")
    assert "server.toml" in str(err.value) and expected in str(err.value)
    assert ":pw@" not in str(err.value), "a password in a broker URL was shown"


def test_the_default_is_the_local_executor_with_no_broker() -> None:
    config = parse_config(dict(BASE), ServerConfig, "server.toml")
    assert (config.processing.executor, config.processing.broker_url) == ("local", None)


def test_server_worker_refuses_a_local_executor_configuration(tmp_path: Path) -> None:
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}")
    ctx.close()
    done = subprocess.run([*CLI, "worker", "--config", str(ctx.config_path)], capture_output=True, text=True,
                          timeout=60, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert done.returncode == 1
    assert "processing.executor is 'local'" in done.stderr and "executor = 'celery'" in done.stderr


def _epochs(ctx: ServerContext, n: int) -> None:
    for i in range(n):
        upload_pair(ctx, T0 + timedelta(hours=6 * i), i)
    InboxWatcher(ctx).run_once()
    assert len(pair_pending(ctx)) == n


def _results(ctx: ServerContext) -> tuple[list[tuple[int, str, str]], list[tuple[int, str, float]]]:
    with ctx.sessions() as s:
        products = sorted((p.epoch_id, p.name, p.sha256) for p in s.scalars(select(Product)).all())
        series = sorted((v.epoch_id, v.point_id, v.displacement_m) for v in s.scalars(select(SeriesValue)).all())
    return products, series


@pytest.mark.postgres
def test_a_celery_worker_gives_the_local_executors_results(tmp_path: Path, pg_url: str) -> None:
    for side in ("local", "celery"):
        (tmp_path / side).mkdir()
    local = make_server(tmp_path / "local", f"sqlite:///{tmp_path / 'local.db'}", processing={"stages": STAGES})
    _epochs(local, 4)
    assert process_available(local) == ["done"] * 4
    with private_queue() as queue:
        ctx = make_server(tmp_path / "celery", pg_url, processing=celery_processing(
            queue, stages=STAGES, heartbeat_s=0.5, worker_timeout_s=5.0, lease_s=10.0))
        _epochs(ctx, 4)
        worker = start_worker(ctx.config_path, "node-a")  # type: ignore[arg-type]
        try:
            assert dispatch(ctx) == 4
            assert dispatch(ctx) == 0, "messages already waiting were published again"

            def all_done() -> bool:
                with ctx.sessions() as s:
                    return {j.state for j in s.scalars(select(Job)).all()} == {"done"}
            wait_for(all_done, 60, "the worker processing 4 epochs")
        finally:
            stop_workers([worker])
        assert _results(ctx) == _results(local)
        with ctx.sessions() as s:
            workers = s.scalars(select(Worker)).all()
            assert [(w.host, w.executor) for w in workers] == [("node-a", "celery")]
            assert workers[0].stopped_at is not None, "a cleanly stopped worker is marked stopped"
            assert {j.worker for j in s.scalars(select(Job)).all()} == {workers[0].name}
        ctx.close()
    local.close()
