"""kill -9 of the server mid-ingest and mid-processing, then restart: nothing lost, nothing doubled."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import func, select

from server.db.models import Capture, Epoch, Job, Product, StageRun
from tests.server.factory import STATIONS, T0, make_server, upload_pair

CLI = [sys.executable, "-c", "import sys; from shared.cli import main; sys.exit(main())", "server"]


def _start(args: list[str], config: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    with open(config.parent / f"stderr-{time.monotonic_ns()}.txt", "wb") as err:
        return subprocess.Popen([*CLI, *args, "--config", str(config)], env=env, stdout=subprocess.DEVNULL,
                                stderr=err)


def _finish(proc: subprocess.Popen[bytes], timeout_s: float = 60.0) -> None:
    """Wait for a command to end and require success."""
    proc.wait(timeout=timeout_s)
    assert proc.returncode == 0, f"command failed with {proc.returncode}"


def _wait_for(predicate, timeout_s: float = 30.0) -> None:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError("condition not reached in time")


@pytest.mark.slow
@pytest.mark.parametrize("kill_after", [10])
def test_kill_9_mid_ingest_loses_and_doubles_nothing(tmp_path: Path, kill_after: int) -> None:
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}")
    uploads = [u for i in range(25) for u in upload_pair(ctx, T0 + timedelta(minutes=i), i)]
    receipts = [ctx.paths.inbox / s / "receipts" for s in STATIONS.values()]

    def n_receipts() -> int:
        return sum(1 for d in receipts for p in d.iterdir() if not p.name.startswith("."))

    proc = _start(["ingest", "--loop"], ctx.config_path)  # type: ignore[arg-type]
    _wait_for(lambda: n_receipts() >= kill_after)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = _start(["ingest"], ctx.config_path)  # type: ignore[arg-type]
    _finish(done)
    with ctx.sessions() as s:
        rows = s.execute(select(Capture.capture_id, Capture.sha256)).all()
        epochs = s.scalars(select(Epoch)).all()
    assert sorted(rows) == sorted((u.capture_id, u.sha256) for u in uploads)
    assert len(epochs) == 25 and all(e.complete for e in epochs)
    for u in uploads:
        assert not u.image.exists() and not u.sidecar.exists()
        doc = json.loads((u.image.parent / "receipts" / f"{u.capture_id}.json").read_text())
        assert doc["status"] in ("stored", "duplicate") and doc["sha256"] == u.sha256
    archived = [p for p in ctx.paths.archive.rglob("*.jpg")]
    assert len(archived) == len(uploads)
    assert list(ctx.paths.quarantine.rglob("reason.json")) == []
    ctx.close()


SLOW_STAGE = '''
import os, time
from pathlib import Path
from server.processing.stages import ProductOut, SeriesOut, StageResult
from shared.fsutil import atomic_write_text

def slow(ctx):
    """Count calls, take a while, write one product and a series value."""
    log = Path(os.environ["SW_STAGE_LOG"])
    with open(log, "a") as fh:
        fh.write(f"{ctx.epoch_id} {ctx.attempt}\\n")
    time.sleep(float(os.environ.get("SW_STAGE_SLEEP", "0.3")))
    ctx.product_dir.mkdir(parents=True, exist_ok=True)
    path = ctx.product_dir / "displacement.json"
    atomic_write_text(path, '{"format_version": 1, "epoch": %d}' % ctx.epoch_id)
    return StageResult(qc={"verify_seen": "verify" in ctx.results},
                       products=[ProductOut("displacement.json", path, "json")],
                       series=[SeriesOut("p1", 0.01 * ctx.epoch_id, zone="lobe")])
'''


@pytest.mark.slow
def test_kill_9_mid_processing_resumes_without_doubles(tmp_path: Path) -> None:
    stage_file = tmp_path / "slowstage.py"
    stage_file.write_text(SLOW_STAGE)
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}",
                      processing={"stages": ["verify", f"{stage_file}:slow"], "lease_s": 1.0, "heartbeat_s": 0.2,
                                  "poll_interval_s": 0.1, "backoff_s": 0.0})
    from server.ingest.watcher import InboxWatcher
    from server.pairing import pair_pending
    for i in range(4):
        upload_pair(ctx, T0 + timedelta(hours=i), i)
    InboxWatcher(ctx).run_once()
    assert len(pair_pending(ctx)) == 4
    log = tmp_path / "stage.log"
    os.environ["SW_STAGE_LOG"] = str(log)
    os.environ["SW_STAGE_SLEEP"] = "5"
    try:
        proc = _start(["process", "--loop"], ctx.config_path)  # type: ignore[arg-type]
        _wait_for(lambda: log.exists() and log.read_text().count("\n") >= 1)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        os.environ["SW_STAGE_SLEEP"] = "0.05"
        time.sleep(1.1)  # the dead worker's lease runs out
        done = _start(["process"], ctx.config_path)  # type: ignore[arg-type]
        _finish(done)
    finally:
        os.environ.pop("SW_STAGE_LOG", None)
        os.environ.pop("SW_STAGE_SLEEP", None)
    calls = log.read_text().split()
    with ctx.sessions() as s:
        assert {j.state for j in s.scalars(select(Job)).all()} == {"done"}
        assert {e.state for e in s.scalars(select(Epoch)).all()} == {"done"}
        verify_runs = s.execute(select(StageRun.epoch_id, func.count()).where(
            StageRun.stage == "verify", StageRun.status == "done").group_by(StageRun.epoch_id)).all()
        assert sorted(n for _, n in verify_runs) == [1, 1, 1, 1], "a done stage was run again"
        slow_done = s.execute(select(StageRun.epoch_id, StageRun.attempt).where(
            StageRun.stage.like("%slow"), StageRun.status == "done")).all()
        assert len(slow_done) == 4
        abandoned = s.scalars(select(StageRun).where(StageRun.status == "abandoned")).all()
        assert len(abandoned) == 1 and abandoned[0].attempt == 1
        assert s.scalar(select(func.count()).select_from(Product).where(Product.name == "displacement.json")) == 4
        resumed = s.get(Job, abandoned[0].epoch_id)
        assert resumed is None or resumed.attempts >= 1
    # the killed epoch's slow stage ran twice (attempt 1 killed, attempt 2 done); the others once
    assert len(calls) // 2 == 5
    ctx.close()
