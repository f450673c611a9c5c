"""The server as a Python API: create a data dir, run one round of everything, or run it all (`serve`).

Typical use (this is what `slopewatch demo` drives):

    config_path = init_server("out/server", "out/site.toml", recipients=["hazard@example.org"],
                              smtp_port=8025)
    ctx = ServerContext.open(config_path)
    tick(ctx)          # ingest -> pair -> process -> alerts -> mail, once
"""

from __future__ import annotations

import multiprocessing
import signal
import threading
import time
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

import tomli_w

from server.alerts.engine import evaluate
from server.context import ServerContext, now_utc
from server.db.migrate import upgrade
from server.ingest.watcher import InboxWatcher
from server.mail import send_pending
from server.pairing import pair_pending
from server.processing.worker import process_available, worker_loop
from shared.config import load_config, parse_config
from shared.config.server import ServerConfig
from shared.config.site import SiteConfig
from shared.errors import SlopewatchError
from shared.fsutil import atomic_write_bytes
from shared.log import get_logger

log = get_logger("server.service")


def init_server(data_dir: str | Path, site_file: str | Path, *, database_url: str | None = None,
                recipients: Sequence[str] = (), smtp_host: str = "127.0.0.1", smtp_port: int = 25,
                stages: Sequence[str] | None = None, listen_port: int = 8080, overwrite: bool = False,
                **sections: Any) -> Path:
    """Write DATA_DIR/server.toml for a site, migrate the database and create one inbox per station.

    Extra keyword arguments are server.toml sections (e.g. pairing={"tolerance_s": 3}); returns the path
    of the written server.toml.
    """
    data = Path(data_dir).resolve()
    site_path = Path(site_file).resolve()
    load_config(site_path, SiteConfig)
    target = data / "server.toml"
    if target.exists() and not overwrite:
        raise SlopewatchError(f"{target} exists already; pass overwrite to replace it")
    doc: dict[str, Any] = {
        "data_dir": str(data), "site_file": str(site_path), "listen_port": listen_port,
        "database_url": database_url or f"sqlite:///{data / 'slopewatch.db'}",
        "alerts": {"recipients": list(recipients), "smtp": {"host": smtp_host, "port": smtp_port}},
    }
    if stages is not None:
        doc["processing"] = {"stages": list(stages)}
    for key, value in sections.items():
        if isinstance(value, dict) and isinstance(doc.get(key), dict):
            doc[key] = _merge(doc[key], value)
        else:
            doc[key] = value
    config = parse_config(doc, ServerConfig, str(target))
    data.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(target, tomli_w.dumps(config.model_dump(exclude_none=True)).encode())
    ctx = ServerContext.open(target)
    try:
        upgrade(ctx.engine)
        ctx.ensure_layout()
        ctx.sync_stations()
    finally:
        ctx.close()
    return target


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def prepare(ctx: ServerContext) -> None:
    """Migrate the database and create folders and station rows (idempotent; every process may call it)."""
    upgrade(ctx.engine)
    ctx.ensure_layout()
    ctx.sync_stations()


def tick(ctx: ServerContext, now: datetime | None = None, *, process: bool = True, health: bool = True,
         mail: bool = True) -> dict[str, Any]:
    """One round: ingest, pair, process due epochs (in this process), evaluate alerts, send mail."""
    report: dict[str, Any] = {"ingest": InboxWatcher(ctx).run_once(now).as_dict()}
    report["new_epochs"] = pair_pending(ctx, now)
    if process:
        report["processed"] = process_available(ctx)
    report["notifications"] = evaluate(ctx, now, health=health)
    if mail:
        sent = send_pending(ctx, now)
        report["mail"] = {"sent": sent.sent, "waiting": sent.failed, "error": sent.error}
    return report


class Scheduler:
    """The background loop of `serve`: ingest and pairing every poll, health and mail on their periods."""

    def __init__(self, ctx: ServerContext, *, process_inline: bool) -> None:
        self.ctx = ctx
        self.process_inline = process_inline
        self.stop = threading.Event()
        self._last_health = 0.0
        self.thread = threading.Thread(target=self._run, name="slopewatch-scheduler", daemon=True)

    def _run(self) -> None:
        cfg = self.ctx.config
        while not self.stop.is_set():
            health = time.monotonic() - self._last_health >= cfg.alerts.evaluate_interval_s
            try:
                tick(self.ctx, process=self.process_inline, health=health)
                if health:
                    self._last_health = time.monotonic()
            except Exception as exc:  # the loop must survive one bad round
                log.error("tick_failed", exc_info=True, error=str(exc))
            self.stop.wait(cfg.ingest.poll_interval_s)


def serve(config_path: str | Path, *, workers: int | None = None) -> int:
    """Run API, ingest, pairing, worker processes, alerts and mail in one process until SIGINT/SIGTERM."""
    import uvicorn

    from server.api.app import create_app

    ctx = ServerContext.open(config_path)
    prepare(ctx)
    n_workers = ctx.config.processing.workers if workers is None else workers
    spawn = multiprocessing.get_context("spawn")
    procs: list[Any] = []
    for _ in range(n_workers):
        proc = spawn.Process(target=worker_loop, args=(str(config_path),), daemon=True)
        proc.start()
        procs.append(proc)
    scheduler = Scheduler(ctx, process_inline=n_workers == 0)
    scheduler.thread.start()
    api_ctx = ServerContext.open(config_path, read_only_engine=True)
    server = uvicorn.Server(uvicorn.Config(create_app(api_ctx), host=ctx.config.listen_host,
                                           port=ctx.config.listen_port, log_level=ctx.config.log_level,
                                           access_log=False))
    log.info("serving", host=ctx.config.listen_host, port=ctx.config.listen_port, workers=n_workers,
             started=now_utc().isoformat())
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGTERM, signal.SIGINT)}
    api_thread = threading.Thread(target=server.run, name="slopewatch-api", daemon=True)
    api_thread.start()
    try:
        while not stop.is_set() and api_thread.is_alive():
            _restart_dead_workers(procs, spawn, str(config_path))
            stop.wait(1.0)
    finally:
        log.info("stopping")
        server.should_exit = True
        api_thread.join(timeout=30)
        scheduler.stop.set()
        scheduler.thread.join(timeout=30)
        for proc in procs:
            proc.terminate()
        for proc in procs:
            proc.join(timeout=30)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        api_ctx.close()
        ctx.close()
    return 0


def _restart_dead_workers(procs: list[Any], spawn: Any, config_path: str) -> None:
    """A worker that died (OOM, segfault in a native library) is replaced; its epoch resumes by lease."""
    for i, proc in enumerate(procs):
        if not proc.is_alive():
            log.warning("worker_died", pid=proc.pid, exitcode=proc.exitcode)
            procs[i] = spawn.Process(target=worker_loop, args=(config_path,), daemon=True)
            procs[i].start()
