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
from collections.abc import Callable, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

import tomli_w
from sqlalchemy.exc import SQLAlchemyError

from server.alerts.engine import evaluate
from server.context import ServerContext, now_utc
from server.db.migrate import upgrade
from server.db.session import database_problem
from server.ingest.watcher import InboxWatcher
from server.mail import send_pending
from server.pairing import pair_pending
from server.processing.dispatch import run_due
from server.processing.stages import check_stages
from server.processing.worker import worker_loop
from shared.config import load_config, parse_config
from shared.config.context import check_context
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
    site = load_config(site_path, SiteConfig)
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
    check_stages(config, str(target))  # an unknown stage is refused before anything is written
    check_context(config, site, str(target), str(site_path))
    data.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(target, tomli_w.dumps(config.model_dump(exclude_none=True)).encode())
    ctx = ServerContext.open(target)
    try:
        upgrade(ctx.engine)
        ctx.ensure_layout()
        ctx.sync_stations()
    except SQLAlchemyError as exc:
        raise database_problem(config.database_url, exc, str(target)) from None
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
    """One round: ingest, pair, process due epochs (here; with executor = 'celery' hand them to the workers),
    evaluate alerts, send mail.

    Each step runs even when an earlier one failed (a broken ingest must not silence the alerts); the
    failures are logged and listed under "errors" by step.
    """
    report: dict[str, Any] = {}
    errors: dict[str, str] = {}

    def step(name: str, action: Callable[[], Any]) -> None:
        try:
            report[name] = action()
        except Exception as exc:
            errors[name] = f"{type(exc).__name__}: {exc}"[:500]
            log.error("step_failed", step=name, exc_info=True, error=errors[name])

    step("ingest", lambda: InboxWatcher(ctx).run_once(now).as_dict())
    step("new_epochs", lambda: pair_pending(ctx, now))
    if process:
        step("processed", lambda: run_due(ctx))
    step("notifications", lambda: evaluate(ctx, now, health=health))
    if mail:
        def _mail() -> dict[str, Any]:
            sent = send_pending(ctx, now)
            return {"sent": sent.sent, "waiting": sent.failed, "error": sent.error}
        step("mail", _mail)
    if errors:
        report["errors"] = errors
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


class BackgroundServer:
    """API (uvicorn), scheduler and worker processes in background threads: what `serve` runs.

    In the demo: `with BackgroundServer(config_path) as srv: ...; srv.url`. With workers=0 the scheduler
    processes epochs itself, so stages registered with register_stage() in this process are found; worker
    processes (spawned) find the built-in stages, 'module:function' ones and those processing.plugin_modules register.
    """

    def __init__(self, config_path: str | Path, *, workers: int | None = None, api: bool = True) -> None:
        self.config_path = str(config_path)
        self.ctx = ServerContext.open(config_path)
        prepare(self.ctx)
        self.workers = self.ctx.config.processing.workers if workers is None else workers
        if self.ctx.config.processing.executor == "celery":
            self.workers = 0  # the Celery workers (`slopewatch server worker`) run the jobs; the rounds dispatch
        self.api = api
        self._spawn = multiprocessing.get_context("spawn")
        self.procs: list[Any] = []
        self.scheduler = Scheduler(self.ctx, process_inline=self.workers == 0)
        self._api_ctx: ServerContext | None = None
        self._server: Any = None
        self._api_thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        """Base URL of the API."""
        return f"http://{self.ctx.config.listen_host}:{self.ctx.config.listen_port}"

    def start(self) -> None:
        """Start workers, the scheduler and the API; returns once the API listens."""
        for _ in range(self.workers):
            self.procs.append(self._start_worker())
        self.scheduler.thread.start()
        if self.api:
            import uvicorn

            from server.api.app import create_app
            self._api_ctx = ServerContext.open(self.config_path, read_only_engine=True)
            cfg = self.ctx.config
            self._server = uvicorn.Server(uvicorn.Config(create_app(self._api_ctx), host=cfg.listen_host,
                                                         port=cfg.listen_port, log_level=cfg.log_level,
                                                         access_log=False, lifespan="off"))
            self._api_thread = threading.Thread(target=self._server.run, name="slopewatch-api", daemon=True)
            self._api_thread.start()
            deadline = time.monotonic() + 30
            while not self._server.started:
                if not self._api_thread.is_alive() or time.monotonic() > deadline:
                    raise SlopewatchError(f"the API could not listen on {self.url}")
                time.sleep(0.02)
        log.info("serving", url=self.url, workers=self.workers, started=now_utc().isoformat())

    def _start_worker(self) -> Any:
        proc = self._spawn.Process(target=worker_loop, args=(self.config_path,), daemon=True)
        proc.start()
        return proc

    def supervise(self) -> bool:
        """Replace dead workers (their epochs resume by lease); False when the API thread has ended."""
        for i, proc in enumerate(self.procs):
            if not proc.is_alive():
                log.warning("worker_died", pid=proc.pid, exitcode=proc.exitcode)
                self.procs[i] = self._start_worker()
        return self._api_thread is None or self._api_thread.is_alive()

    def stop(self) -> None:
        """Stop the API, the scheduler (after its current round) and the workers."""
        log.info("stopping")
        if self._server is not None:
            self._server.should_exit = True
        if self._api_thread is not None:
            self._api_thread.join(timeout=30)
        self.scheduler.stop.set()
        if self.scheduler.thread.is_alive():
            self.scheduler.thread.join(timeout=60)
        for proc in self.procs:
            proc.terminate()
        for proc in self.procs:
            proc.join(timeout=30)
        if self._api_ctx is not None:
            self._api_ctx.close()
        self.ctx.close()

    def __enter__(self) -> BackgroundServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def serve(config_path: str | Path, *, workers: int | None = None) -> int:
    """Run API, ingest, pairing, worker processes, alerts and mail in one process until SIGINT/SIGTERM."""
    runner = BackgroundServer(config_path, workers=workers)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        runner.start()
        while not stop.is_set() and runner.supervise():
            stop.wait(1.0)
    finally:
        runner.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
