"""Processing queue: stages from the registry, products and QC stored, retries with backoff, rejection."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from datetime import timedelta
from pathlib import Path

import cv2
import numpy as np
import pytest
from sqlalchemy import select

from server.context import ServerContext, now_utc
from server.db.models import Epoch, Job, Product, SeriesValue, Stabilisation, StageRun, Worker
from server.db.session import transaction
from server.ingest.watcher import InboxWatcher
from server.pairing import pair_pending
from server.processing.queue import claim, retry_delay_s
from server.processing.stages import (
    EpochContext,
    EpochRejected,
    ProductOut,
    SeriesOut,
    StabilisationOut,
    StageResult,
    register_stage,
    resolve_stage,
)
from server.processing.worker import process_available
from shared.errors import SlopewatchError
from shared.fsutil import atomic_write_text
from tests.server.factory import STATIONS, T0, make_server, upload, upload_pair

CALLS: list[tuple[int, int]] = []


def fake_displacement(ctx: EpochContext) -> StageResult:
    """A stand-in for the pipeline's displacement stage: values grow with the epoch."""
    CALLS.append((ctx.epoch_id, ctx.attempt))
    assert "verify" in ctx.results and "left" in ctx.results["verify"]
    ctx.product_dir.mkdir(parents=True, exist_ok=True)
    path = ctx.product_dir / "displacement.geojson"
    atomic_write_text(path, '{"type": "FeatureCollection", "features": []}')
    d = 0.002 * ctx.epoch_id ** 2
    return StageResult(qc={"points": 2, "reference": ctx.reference.epoch_id if ctx.reference else None},
                       products=[ProductOut("displacement.geojson", path, "geojson", {"max_m": d})],
                       stabilisations=[StabilisationOut("left", 0.001, 0.002, 0.003, 400, 0.3)],
                       series=[SeriesOut("p1", d, zone="lobe"), SeriesOut("p2", d / 2, zone="lobe")])


def flaky(ctx: EpochContext) -> StageResult:
    """Fails every time."""
    raise RuntimeError("disk on fire")


def refuses(ctx: EpochContext) -> StageResult:
    """Rejects every epoch for a reason in the data."""
    raise EpochRejected("too few inliers (3): fog?")


def sleepy(ctx: EpochContext) -> StageResult:
    """Runs over its time limit."""
    time.sleep(3)
    return StageResult()


register_stage("test_displacement", fake_displacement, replace=True)
register_stage("test_flaky", flaky, replace=True)
register_stage("test_refuses", refuses, replace=True)
register_stage("test_sleepy", sleepy, replace=True)


def _epochs(ctx: ServerContext, n: int, hours: float = 6.0) -> None:
    for i in range(n):
        upload_pair(ctx, T0 + timedelta(hours=hours * i), i)
    InboxWatcher(ctx).run_once()
    assert len(pair_pending(ctx)) == n


def test_stages_store_products_qc_timings_and_series(tmp_path: Path, db_url: str) -> None:
    ctx = make_server(tmp_path, db_url, processing={"stages": ["verify", "test_displacement"]})
    _epochs(ctx, 3)
    assert process_available(ctx) == ["done", "done", "done"]
    with ctx.sessions() as s:
        runs = s.scalars(select(StageRun).order_by(StageRun.id)).all()
        assert [(r.stage, r.status) for r in runs] == [("verify", "done"), ("test_displacement", "done")] * 3
        assert all(r.duration_s is not None and r.duration_s >= 0 for r in runs)
        assert runs[0].qc is not None and runs[0].qc["left"]["preview_px"] == [20, 15]
        products = s.scalars(select(Product).where(Product.epoch_id == 1).order_by(Product.name)).all()
        assert [p.name for p in products] == ["displacement.geojson", "preview_left.png", "preview_right.png"]
        assert all(ctx.paths.resolve(p.path).stat().st_size == p.byte_size for p in products)
        series = s.scalars(select(SeriesValue).where(SeriesValue.point_id == "p1")
                           .order_by(SeriesValue.t_utc)).all()
        assert [round(v.displacement_m, 6) for v in series] == [0.002, 0.008, 0.018]
        slope = np.polyfit([0.0, 0.25, 0.5], [0.002, 0.008, 0.018], 1)[0]  # the robust series' line, 3 epochs
        assert [v.velocity_m_per_day for v in series] == pytest.approx([slope] * 3)
        assert all(v.velocity_sigma_m_per_day is not None and v.velocity_sigma_m_per_day > 0 for v in series)
        assert all(v.acceleration_m_per_day2 is None and "need 5" in str(v.kinematics_note) for v in series)
        assert s.scalars(select(Stabilisation)).all()[0].inliers == 400
        assert {e.state for e in s.scalars(select(Epoch)).all()} == {"done"}
    ctx.close()


def test_failures_retry_with_backoff_then_fail(tmp_path: Path) -> None:
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}",
                      processing={"stages": ["verify", "test_flaky"], "max_attempts": 3, "backoff_s": 60.0})
    _epochs(ctx, 1)
    assert process_available(ctx) == ["retry"]
    with ctx.sessions() as s:
        job = s.scalars(select(Job)).one()
        assert job.state == "queued" and job.attempts == 1 and "disk on fire" in (job.last_error or "")
        delay = (job.next_run_at - job.updated_at).total_seconds()
        assert delay == pytest.approx(60.0, abs=0.01)
    assert process_available(ctx) == []  # not due yet
    for expected in ("retry", "failed"):
        with transaction(ctx.sessions) as s:
            job = s.scalars(select(Job)).one()
            job.next_run_at = job.next_run_at - timedelta(hours=1)
        assert process_available(ctx) == [expected]
    with ctx.sessions() as s:
        assert s.scalars(select(Job)).one().state == "failed"
        assert s.scalars(select(Epoch)).one().state == "failed"
        verify = s.scalars(select(StageRun).where(StageRun.stage == "verify")).all()
        assert len(verify) == 1, "verify was done once and is not repeated on retries"
    assert [retry_delay_s(n, 10.0) for n in (1, 2, 3, 20)] == [10.0, 20.0, 40.0, 640.0]
    ctx.close()


def test_rejection_is_final_with_reason(tmp_path: Path) -> None:
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}", processing={"stages": ["test_refuses"]})
    _epochs(ctx, 1)
    assert process_available(ctx) == ["rejected"]
    with ctx.sessions() as s:
        epoch = s.scalars(select(Epoch)).one()
        assert epoch.state == "rejected" and "fog" in (epoch.reason or "")
        assert s.scalars(select(Job)).one().state == "done"
    ctx.close()


def test_stage_timeout_counts_as_failure(tmp_path: Path) -> None:
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}",
                      processing={"stages": ["test_sleepy"], "stage_timeout_s": 0.2, "max_attempts": 1})
    _epochs(ctx, 1)
    assert process_available(ctx) == ["failed"]
    with ctx.sessions() as s:
        assert "StageTimeout" in (s.scalars(select(Job)).one().last_error or "")
    ctx.close()


def test_verify_rejects_a_black_picture(tmp_path: Path) -> None:
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}")
    ok, black = cv2.imencode(".jpg", np.zeros((120, 160), np.uint8))
    assert ok
    upload(ctx, STATIONS["left"], T0, 0, data=black.tobytes())
    upload(ctx, STATIONS["right"], T0 + timedelta(seconds=0.2), 0)
    InboxWatcher(ctx).run_once()
    pair_pending(ctx)
    assert process_available(ctx) == ["rejected"]
    with ctx.sessions() as s:
        assert "dark" in (s.scalars(select(Epoch)).one().reason or "")
    ctx.close()


def test_a_lost_lease_is_taken_over(tmp_path: Path) -> None:
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}", processing={"lease_s": 60.0})
    _epochs(ctx, 1)
    now = now_utc()
    with transaction(ctx.sessions) as s:
        assert claim(s, "dead-worker", now, 60.0) is not None
    with transaction(ctx.sessions) as s:
        assert claim(s, "other", now + timedelta(seconds=30), 60.0) is None
    with transaction(ctx.sessions) as s:
        job = claim(s, "other", now + timedelta(seconds=61), 60.0)
        assert job is not None and job.worker == "other" and job.attempts == 2
    ctx.close()


def test_a_silent_or_stopped_worker_on_any_host_is_retaken_at_once_not_after_its_lease(tmp_path: Path) -> None:
    """The workers table's heartbeats, not a local pid check: dead workers on other hosts lose their job too."""
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}",
                      processing={"lease_s": 1800.0, "heartbeat_s": 5.0, "worker_timeout_s": 30.0})
    _epochs(ctx, 3)
    now = now_utc()
    held: dict[str, int] = {}
    with transaction(ctx.sessions) as s:
        for name, seen_s_ago, stopped in (("far-a:11", 31.0, False), ("far-b:12", 2.0, False),
                                          ("far-c:13", 1.0, True)):
            s.add(Worker(name=name, host=name[:5], pid=int(name[-2:]), executor="celery",
                         started_at=now - timedelta(hours=1), seen_at=now - timedelta(seconds=seen_s_ago),
                         stopped_at=now if stopped else None))
            job = claim(s, name, now, 1800.0)
            assert job is not None
            held[name] = job.epoch_id
    assert process_available(ctx, worker="here:1") == ["done", "done"]
    with ctx.sessions() as s:
        states = {j.epoch_id: (j.state, j.attempts) for j in s.scalars(select(Job)).all()}
    assert states == {held["far-a:11"]: ("done", 2), held["far-b:12"]: ("running", 1),
                      held["far-c:13"]: ("done", 2)}
    ctx.close()


def test_unknown_stage_names_are_refused() -> None:
    with pytest.raises(SlopewatchError, match="unknown stage"):
        resolve_stage("no_such_stage")
    with pytest.raises(SlopewatchError, match="cannot be loaded"):
        resolve_stage("no.such.module:fn")
    with pytest.raises(SlopewatchError, match="cannot be loaded"):
        resolve_stage("/no/such/file.py:fn")


def test_promoting_a_reference_reprocesses_later_epochs_against_it(tmp_path: Path) -> None:
    from server.reference import promote_reference, reference_epoch
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}",
                      processing={"stages": ["verify", "test_displacement"]})
    _epochs(ctx, 3)
    assert process_available(ctx) == ["done"] * 3
    with pytest.raises(SlopewatchError, match="does not exist"):
        promote_reference(ctx, 99)
    assert promote_reference(ctx, 1, reprocess_later=True) == [2, 3]
    assert reference_epoch(ctx) == 1
    assert process_available(ctx) == ["done", "done"]
    with ctx.sessions() as s:
        runs = s.scalars(select(StageRun).where(StageRun.stage == "test_displacement", StageRun.status == "done")
                         .order_by(StageRun.epoch_id)).all()
        assert [(r.epoch_id, (r.qc or {}).get("reference")) for r in runs] == [(1, None), (2, 1), (3, 1)]
        superseded = s.scalars(select(StageRun).where(StageRun.status == "superseded")).all()
        assert sorted(r.epoch_id for r in superseded) == [2, 2, 3, 3]
        assert len(s.scalars(select(SeriesValue).where(SeriesValue.point_id == "p1")).all()) == 3
    ctx.close()


def test_the_first_good_epoch_becomes_the_reference_and_status_says_so(tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from server.reference import comparison_state, reference_epoch
    from shared.cli import main

    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}",
                      processing={"stages": ["verify", "test_displacement"]})
    state = comparison_state(ctx)
    assert state["reference"] is None and "no epoch yet" in state["why"]
    _epochs(ctx, 1)
    assert process_available(ctx) == ["done"]
    assert reference_epoch(ctx) == 1
    state = comparison_state(ctx)
    assert state["reference"]["chosen"] == "automatic" and "nothing has been compared" in state["why"]
    upload_pair(ctx, T0 + timedelta(hours=6), 1)
    InboxWatcher(ctx).run_once()
    pair_pending(ctx)
    assert process_available(ctx) == ["done"]
    with ctx.sessions() as s:
        run = s.scalar(select(StageRun).where(StageRun.epoch_id == 2, StageRun.stage == "test_displacement"))
        assert run is not None and (run.qc or {})["reference"] == 1  # compared with the automatic reference
    assert main(["server", "status", "--config", str(tmp_path / "server.toml")]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["comparison"] == {"reference": {"epoch_id": 1, "t_utc": status["comparison"]["reference"]["t_utc"],
                                                  "chosen": "automatic"}, "compared_epochs": 1, "can_compare": True}
    ctx.close()


def _server_with_stages(tmp_path: Path, stages: str) -> Path:
    """A server data dir whose server.toml names these stages (a TOML list's inside); its path."""
    make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}").close()
    config = tmp_path / "server.toml"
    text = config.read_text()
    text = text.replace('stages = [\n    "verify",\n]', f"stages = [{stages}]")
    text = text.replace('stages = ["verify"]', f"stages = [{stages}]")
    assert f"stages = [{stages}]" in text
    config.write_text(text)
    return config


def test_unknown_stage_names_are_refused_when_the_configuration_is_loaded(tmp_path: Path) -> None:
    config = _server_with_stages(tmp_path, '"verify", "stabilize"')
    with pytest.raises(SlopewatchError, match=r"processing.stages\[1\] = 'stabilize': unknown stage; known: .*"
                                              r"'change'.*'stabilise'.*'surface'.*'verify'"):
        ServerContext.open(config)


def test_a_worker_imports_its_stages_modules_when_it_starts_not_in_its_first_epoch(tmp_path: Path) -> None:
    config = _server_with_stages(tmp_path, '"verify", "surface"')
    code = ("import sys\n"
            "from server.context import ServerContext\n"
            "from server.processing.stages import preload_stages\n"
            f"ctx = ServerContext.open({str(config)!r})\n"
            "mod = 'server.processing.photogrammetry'\n"
            "before = mod in sys.modules\n"
            "preload_stages(ctx.config)\n"
            "print(before, mod in sys.modules)\n")
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=root,
                         env={**os.environ, "PYTHONPATH": str(root)}, check=True).stdout.split()
    assert out == ["False", "True"]
