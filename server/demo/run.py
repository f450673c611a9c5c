"""The demo's orchestration: twin, mail sink, clock, server, two station daemons, then a plain summary."""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import tomli_w

from server.alerts.rules import MOVEMENT_GROUP
from server.context import ServerContext
from server.demo.mailsink import MailSink, free_port
from server.demo.report import epoch_rows, print_summary
from server.demo.sftp import LocalSshd, start_local_sshd
from server.reference import reference_epoch
from server.service import BackgroundServer, init_server
from server.tokens import create_token
from shared.errors import SlopewatchError
from shared.fsutil import atomic_write_text

MARKER = ".slopewatch-demo"
STATIONS = ("left", "right")
RECIPIENTS = ["hazard-manager@example.org"]


@dataclass(frozen=True)
class DemoOptions:
    """What the user asked for."""

    out: Path
    epochs: int = 5
    scale: float = 0.25
    period_s: float | None = None
    seed: int = 0
    timeout_s: float = 900.0
    serve: bool = False  # keep serving the pages and API after the run, until Ctrl-C


def say(text: str) -> None:
    """One progress line on stdout."""
    print(f"[demo {datetime.now(UTC).strftime('%H:%M:%S')}] {text}", flush=True)


def _check(o: DemoOptions) -> float:
    if not 3 <= o.epochs <= 50:
        raise SlopewatchError(f"--epochs {o.epochs}: expected 3..50 (the first epoch is the reference)")
    if not 0.05 <= o.scale <= 1.0:
        raise SlopewatchError(f"--scale {o.scale}: expected 0.05..1.0")
    period = o.period_s if o.period_s is not None else (30.0 if o.scale <= 0.3 else 60.0)
    if period not in {5.0, 10.0, 15.0, 20.0, 30.0, 60.0}:
        raise SlopewatchError(f"--period-s {period}: expected one of 5, 10, 15, 20, 30, 60 (a cron step)")
    return period


def _prepare_out(out: Path) -> Path:
    """An empty output folder; a previous demo's folder is replaced, anything else is refused."""
    out = out.resolve()
    if out.exists() and any(out.iterdir()):
        if not (out / MARKER).exists():
            raise SlopewatchError(f"--out {out}: exists, is not empty and was not written by the demo")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).write_text("written by slopewatch demo; the next demo run replaces this folder\n")
    return out


def _write_twin(folder: Path, epochs: int, scale: float, seed: int, period_s: float) -> None:
    """The digital twin's scene description and site.toml (the stations render pictures on demand)."""
    from shared.twin.api import site_toml_text
    from shared.twin.config import scenario_config
    from shared.twin.scene import scene_for

    config = scenario_config("saxe", seed=seed, epochs=epochs, scale=scale)
    config.interval_h = period_s / 3600.0
    folder.mkdir(parents=True)
    atomic_write_text(folder / "twin.json", config.model_dump_json(indent=2) + "\n")
    atomic_write_text(folder / "site.toml", site_toml_text(scene_for(config)))


def _station_config(out: Path, key: str, transport: dict[str, Any], twin_dir: Path, period_s: float,
                    zero: datetime, sntp_port: int) -> Path:
    folder = out / "stations" / key
    folder.mkdir(parents=True, exist_ok=True)
    doc: dict[str, Any] = {
        "station_id": key, "spool_dir": str(folder / "spool"), "state_dir": str(folder / "state"),
        "camera": {"type": "twin", "twin_dir": str(twin_dir), "camera": key, "epoch_every_s": period_s,
                   "epoch_zero_utc": zero, "capture_timeout_s": 300.0},
        "schedule": {"capture_cron": f"*/{int(period_s)} * * * * *", "misfire_grace_s": int(period_s),
                     "telemetry_interval_min": 1.0, "clock_check_interval_min": 1.0},
        "upload": {"transport": transport, "poll_interval_s": 1.0,
                   "receipt_wait_s": 120.0, "backoff_initial_s": 1.0, "backoff_max_s": 5.0},
        "clock": {"enabled": True, "sntp_server": "127.0.0.1", "sntp_port": sntp_port, "timeout_s": 2.0},
        "sensors": {"type": "fake"}, "modem": {"type": "none"},
    }
    path = folder / "station.toml"
    atomic_write_text(path, tomli_w.dumps(doc))
    return path


def _spawn(argv: list[str], log_path: Path) -> subprocess.Popen[bytes]:
    log = open(log_path, "ab")  # noqa: SIM115 - owned by the child for its lifetime
    return subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True)


def _stop(proc: subprocess.Popen[bytes], grace_s: float = 20.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)


SNTP_CHILD = ("import sys, time\nfrom station.sim.sntp_responder import SntpResponder\n"
              "r = SntpResponder()\nprint(r.port, flush=True)\n"
              "while True:\n    time.sleep(3600)\n")


def _next_slot(period_s: float, after: datetime) -> datetime:
    seconds = math.ceil(after.timestamp() / period_s) * period_s
    return datetime.fromtimestamp(seconds, UTC)


def run_demo(o: DemoOptions) -> int:
    """Run the demo; 0 when every epoch was processed and the alert was mailed."""
    period_s = _check(o)
    started = time.monotonic()
    out = _prepare_out(o.out)
    twin_dir = out / "twin"
    say(f"writing the digital twin (scenario saxe, seed {o.seed}, {o.epochs} epochs, scale {o.scale}) to {twin_dir}")
    _write_twin(twin_dir, o.epochs, o.scale, o.seed, period_s)

    children: list[subprocess.Popen[bytes]] = []
    local_sshd: list[LocalSshd] = []
    (out / "logs").mkdir()
    sntp = subprocess.Popen([sys.executable, "-c", SNTP_CHILD], stdout=subprocess.PIPE, start_new_session=True)
    children.append(sntp)
    try:
        assert sntp.stdout is not None
        sntp_port = int(sntp.stdout.readline().decode().strip() or "0")
        if not sntp_port:
            raise SlopewatchError("the local SNTP responder did not start")
        with MailSink(out / "mail") as mail:
            say(f"mail sink on 127.0.0.1:{mail.port} writes every message to {out / 'mail'}")
            api_port = free_port()
            config_path = init_server(
                out / "server", twin_dir / "site.toml", recipients=RECIPIENTS, smtp_port=mail.port,
                listen_port=api_port, processing={"workers": 0, "backoff_s": 2.0},
                ingest={"poll_interval_s": 1.0},
                pairing={"timeout_s": 4.0 * period_s},
                alerts={"rules": [{"name": "lobe-displacement", "quantity": "displacement", "zone": "lobe-1",
                                   "attention": 0.10, "alert": 0.30, "alarm": 1.00, "confirm_epochs": 2}],
                        "evaluate_interval_s": 5.0, "repeat_interval_s": 3600.0},
            )
            ctx = ServerContext.open(config_path)
            token = create_token(ctx, "demo-hazard-manager", "read")
            with BackgroundServer(config_path) as server:
                say(f"server up: REST API {server.url}, SQLite {ctx.config.database_url}, "
                    f"processing inline (stages {', '.join(ctx.config.processing.stages)})")
                sshd, how = start_local_sshd(out / "sshd", ctx.paths.station_inbox(STATIONS[0]))
                if sshd is None:
                    how = f"folder transport into the server inboxes ({how})"
                else:
                    local_sshd.append(sshd)
                zero = _next_slot(period_s, datetime.now(UTC) + timedelta(seconds=8))
                for key in STATIONS:
                    inbox = ctx.paths.station_inbox(key)
                    transport = {"type": "folder", "path": str(inbox)} if sshd is None else sshd.transport(inbox)
                    cfg = _station_config(out, key, transport, twin_dir, period_s, zero, sntp_port)
                    children.append(_spawn([sys.executable, "-m", "shared.cli", "station", "run", "--config",
                                            str(cfg)], out / "logs" / f"station-{key}.log"))
                say(f"two station daemons (twin camera; upload: {how}) capture every {period_s:.0f} s from "
                    f"{zero.strftime('%H:%M:%S')} UTC; logs in {out / 'logs'}")
                last_slot_end = zero + timedelta(seconds=period_s * (o.epochs + 1))
                outcome = _follow(ctx, o.epochs, started, o.timeout_s, children, last_slot_end)
                server_url = server.url
                for proc in children[1:]:
                    _stop(proc)
            rows = epoch_rows(ctx, twin_dir, zero, period_s)
            print_summary(out, ctx, rows, server_url, token, config_path, outcome, serving=o.serve)
            ctx.close()
            if o.serve:
                from server.service import serve

                say(f"serving the web pages at {server_url}/ and the API until Ctrl-C")
                serve(config_path)
            return 0 if outcome == "ok" else 1
    finally:
        for proc in children:
            _stop(proc, grace_s=5.0)
        for sshd in local_sshd:
            sshd.stop()


def _follow(ctx: ServerContext, epochs: int, started: float, timeout_s: float,
            children: list[subprocess.Popen[bytes]], last_slot_end: datetime) -> str:
    """Wait for the captures, then for every epoch's processing and the alert mail; announce the reference."""
    from sqlalchemy import select

    from server.db.models import Epoch, Notification

    seen: dict[int, str] = {}
    announced = False
    stations_stopped = False
    finished_at: float | None = None
    while True:
        if time.monotonic() - started > timeout_s:
            return f"timed out after {timeout_s:.0f} s"
        with ctx.sessions() as session:
            states = {e.id: e.state for e in session.scalars(select(Epoch).order_by(Epoch.t_utc)).all()}
            mailed = [n.subject for n in session.scalars(select(Notification)).all()
                      if n.sent_at is not None and n.group == MOVEMENT_GROUP]
        if not stations_stopped:
            for proc in children[1:]:
                if proc.poll() is not None:
                    return f"a station daemon exited with status {proc.returncode} (see logs/)"
            if len(states) >= epochs or datetime.now(UTC) >= last_slot_end:
                say(f"{len(states)} epochs received: stopping the station daemons (SIGTERM)")
                for proc in children[1:]:
                    _stop(proc)
                stations_stopped = True
        for epoch_id, state in states.items():
            if seen.get(epoch_id) != state:
                say(f"epoch {epoch_id}: {state}")
                seen[epoch_id] = state
        reference = reference_epoch(ctx)
        if reference is not None and not announced:
            say(f"epoch {reference} is the reference (the first good epoch, chosen automatically)")
            announced = True
        busy = [i for i, s in states.items() if s in {"new", "queued", "processing"}]
        if stations_stopped and states and not busy and reference_epoch(ctx) is not None:
            if mailed:
                return "ok"
            finished_at = finished_at or time.monotonic()
            if time.monotonic() - finished_at > 30.0:
                return "every epoch was processed, but no displacement alert was mailed"
        time.sleep(1.0)


def read_json(path: Path) -> dict[str, Any]:
    """A JSON document, or an empty one when the file is missing."""
    try:
        data: dict[str, Any] = json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    return data
