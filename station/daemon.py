"""The station daemon: scheduler (UTC cron), capture, upload thread, telemetry, clock check, signals.

Runs in the foreground under any supervisor. Main loop (the only place that pings the systemd watchdog):
wake at least every second, handle SIGHUP reloads and operator requests, refresh status.json.
SIGTERM/SIGINT: stop scheduling, let a running shot finish (it has a hard timeout), abandon an upload
between chunks (the server keeps the .part for the resume), write the last status, exit 0.
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import json
import logging
import logging.handlers
import os
import queue
import signal
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from types import FrameType
from typing import Any

from apscheduler.schedulers.background import BackgroundScheduler
from apscheduler.triggers.cron import CronTrigger
from pydantic import ValidationError

from shared.config import ConfigError, load_config
from shared.config.station import StationConfig
from shared.errors import SlopewatchError
from shared.fsutil import atomic_write_text
from shared.log import KeyValueFormatter, get_logger
from shared.wire import (
    SensorReadings,
    TelemetryDocument,
    dump_telemetry,
    format_utc,
    validation_to_format_error,
)
from station import sdnotify
from station.capture import CaptureOutcome, Capturer
from station.clock import ClockWatch
from station.control import Paths, pending_requests, read_status, write_result, write_status
from station.devices import camera_retries, make_camera, make_modem, make_sensors, make_transport
from station.estimate import configured_shot_bytes
from station.hardware.camera.supervisor import CaptureSupervisor
from station.hardware.modem.serial import LinkManager
from station.hardware.sensors.base import SensorStatus
from station.spool import Spool
from station.uploader import Uploader, in_window

log = get_logger("station.daemon")

STATUS_EVERY_S = 15.0
STATUS_UPLOADING_EVERY_S = 5.0  # fresher progress, rate and time left for `station status` while sending
OUTBOX_MAX_FILES = 1000


def cron_trigger(expr: str) -> CronTrigger:
    """A crontab expression evaluated in UTC (both boxes fire at the same instants).

    Five fields (minute hour day month weekday) as in crontab; six fields put seconds first (demos).
    """
    fields = expr.split()
    if len(fields) == 6:
        second, minute, hour, day, month, weekday = fields
        return CronTrigger(second=second, minute=minute, hour=hour, day=day, month=month, day_of_week=weekday,
                           timezone=UTC)
    return CronTrigger.from_crontab(expr, timezone=UTC)


def next_capture_utc(expr: str, now: datetime | None = None) -> str | None:
    """The next instant of a crontab expression after now, as ISO UTC."""
    nxt = cron_trigger(expr).get_next_fire_time(None, now or datetime.now(UTC))
    return format_utc(nxt) if nxt else None


def previous_capture(status: dict[str, Any] | None) -> CaptureOutcome | None:
    """The last capture a previous run reported, so `station status` still shows it after a restart."""
    last = (status or {}).get("last_capture")
    try:
        return CaptureOutcome(**last) if isinstance(last, dict) else None
    except TypeError:  # written by another version
        return None


class Daemon:
    """One station's long-running process."""

    def __init__(self, config_path: str | Path) -> None:
        self.config_path = Path(config_path)
        self.cfg = load_config(self.config_path, StationConfig)
        self.loaded = self._loaded_info(self.cfg)
        cfg = self.cfg
        self.paths = Paths(cfg.state_dir)
        self.stop = threading.Event()
        self.tick = threading.Event()
        self.wake_upload = threading.Event()
        self.reload_requested = False
        self.spool = Spool(cfg.spool_dir, cfg.spool, repair=True)
        self.clock = ClockWatch(cfg.clock.sntp_server if cfg.clock.enabled else None, cfg.clock.sntp_port,
                                cfg.clock.timeout_s, cfg.clock.tolerance_s)
        self.sensors = make_sensors(cfg.sensors)
        self.modem = make_modem(cfg.modem)
        self.link = self._make_link(cfg)
        retries, delay = camera_retries(cfg)
        self.supervisor = CaptureSupervisor(make_camera(cfg), retries, delay, stop=self.stop)
        self.capturer = Capturer(cfg.station_id, self.supervisor, self.spool, cfg.rules,
                                 configured_shot_bytes(cfg.camera))
        self.uploader = Uploader(self.spool, lambda: make_transport(self.cfg), cfg.upload, stop=self.stop) \
            if cfg.upload.transport is not None else None
        self.device_lock = threading.Lock()
        self.capture_lock = threading.Lock()
        self.last_capture: CaptureOutcome | None = None
        self.last_sensors = SensorStatus(readings=SensorReadings(), ok=False, error="not read yet")
        self.last_modem: dict[str, Any] | None = None
        self.skips: collections.Counter[str] = collections.Counter()
        self.captures_stored = 0
        self.scheduler = BackgroundScheduler(timezone=UTC, job_defaults={
            "coalesce": True, "max_instances": 1, "misfire_grace_time": cfg.schedule.misfire_grace_s})
        self._upload_thread: threading.Thread | None = None
        self._taken: set[str] = set()  # requests handed to a job in this process
        self.longest_pause_s = 0.0  # longest gap between two main-loop turns (watchdog pings) so far
        # reloads run on their own thread: swapping the camera waits for a running (maybe hung) shot, and
        # the main loop must keep pinging the watchdog meanwhile
        self._reloads: queue.Queue[str | None] = queue.Queue()
        self._reload_thread: threading.Thread | None = None
        self._log_handler: logging.Handler | None = None

    def _loaded_info(self, cfg: StationConfig) -> dict[str, Any]:
        """What status.json says about the configuration in force (read-only commands show it)."""
        try:
            digest: str | None = hashlib.sha256(self.config_path.read_bytes()).hexdigest()
        except OSError:
            digest = None
        return {"path": str(self.config_path), "loaded_at_utc": format_utc(datetime.now(UTC)),
                "file_sha256": digest, "running": cfg.model_dump(mode="json")}

    def _make_link(self, cfg: StationConfig) -> LinkManager | None:
        m = cfg.modem
        if m.link_up_command is None and m.link_check_command is None:
            return None
        return LinkManager(self.modem, m.link_up_command, m.link_down_command,
                           m.link_check_command, m.backoff_initial_s, m.backoff_max_s)

    # ---- lifecycle -------------------------------------------------------------------------------

    def run(self) -> int:
        """Run until SIGTERM/SIGINT; return the exit code."""
        self.paths.ensure()
        self.paths.drop_temp_files()
        self._add_file_log()
        with contextlib.suppress(SlopewatchError):  # an unreadable old status only costs the last capture shown
            self.last_capture = self.last_capture or previous_capture(read_status(self.paths))
        atomic_write_text(self.paths.pid, f"{os.getpid()}\n")
        self.spool.recover()
        self.spool.ensure_reserve()
        signal.signal(signal.SIGTERM, self._on_stop)
        signal.signal(signal.SIGINT, self._on_stop)
        signal.signal(signal.SIGHUP, self._on_reload)
        signal.signal(signal.SIGUSR1, self._on_wake)
        sched = self.cfg.schedule
        self.scheduler.add_job(self.capture_job, cron_trigger(sched.capture_cron), id="capture")
        self.scheduler.add_job(self.telemetry_job, "interval", minutes=sched.telemetry_interval_min,
                               id="telemetry", next_run_time=datetime.now(UTC))
        self.scheduler.add_job(self.clock_job, "interval", minutes=sched.clock_check_interval_min, id="clock",
                               next_run_time=datetime.now(UTC))
        self.scheduler.start()
        self._upload_thread = threading.Thread(target=self._upload_loop, name="uploader", daemon=True)
        self._upload_thread.start()
        log.info("started", station_id=self.cfg.station_id, pid=os.getpid(), cron=sched.capture_cron)
        sdnotify.notify("READY=1\nSTATUS=capturing on schedule")
        watchdog = sdnotify.watchdog_interval_s()
        last_status = 0.0
        last_ping = time.monotonic()
        try:
            while not self.stop.is_set():
                self.tick.wait(min(1.0, watchdog or 1.0))
                self.tick.clear()
                now = time.monotonic()
                self.longest_pause_s = max(self.longest_pause_s, now - last_ping)
                last_ping = now
                if watchdog:
                    sdnotify.notify("WATCHDOG=1")
                if self.reload_requested:
                    self.reload_requested = False
                    self._request_reload(None)
                try:
                    self._handle_requests()
                    uploading = self.uploader is not None and self.uploader.current is not None
                    if time.monotonic() - last_status >= (STATUS_UPLOADING_EVERY_S if uploading else STATUS_EVERY_S):
                        self.write_status()
                        last_status = time.monotonic()
                except Exception:  # keep the main loop (and the watchdog pings) alive
                    log.error("main_loop_error", exc_info=True)
        finally:
            self._shutdown()
        return 0

    def _shutdown(self) -> None:
        sdnotify.notify("STOPPING=1")
        log.info("stopping")
        self.stop.set()
        self.wake_upload.set()
        self.scheduler.shutdown(wait=True)
        if self._upload_thread is not None:
            self._upload_thread.join(60.0)
        self.write_status(running=False)
        try:
            if self.paths.pid.read_text().strip() == str(os.getpid()):
                self.paths.pid.unlink()
        except FileNotFoundError:
            pass
        self.sensors.close()
        self.modem.close()
        self.supervisor.camera.close()
        log.info("stopped")
        if self._log_handler is not None:
            logging.getLogger().removeHandler(self._log_handler)
            self._log_handler.close()

    def _add_file_log(self) -> None:
        handler = logging.handlers.RotatingFileHandler(self.paths.log, maxBytes=1_000_000, backupCount=3)
        handler.setFormatter(KeyValueFormatter(with_time=True))
        root = logging.getLogger()
        root.addHandler(handler)
        if root.level == logging.NOTSET or root.level > logging.getLevelName(self.cfg.log_level.upper()):
            root.setLevel(self.cfg.log_level.upper())
        self._log_handler = handler
        logging.getLogger("apscheduler").setLevel(logging.WARNING)

    def _request_reload(self, request_id: str | None) -> None:
        """Hand a reload to the reload thread (started on first use); never blocks the caller."""
        self._reloads.put(request_id)
        if self._reload_thread is None or not self._reload_thread.is_alive():
            self._reload_thread = threading.Thread(target=self._reload_loop, name="reloader", daemon=True)
            self._reload_thread.start()

    def _reload_loop(self) -> None:
        while not self.stop.is_set():
            try:
                request_id = self._reloads.get(timeout=1.0)
            except queue.Empty:
                continue
            try:
                ok = self.reload()
            except Exception:  # a failed reload keeps the running configuration
                log.error("reload_error", exc_info=True)
                ok = False
            if request_id is not None:
                write_result(self.paths, request_id, {"result": "ok" if ok else "refused"})

    def _on_stop(self, signum: int, frame: FrameType | None) -> None:
        self.stop.set()
        self.tick.set()

    def _on_reload(self, signum: int, frame: FrameType | None) -> None:
        self.reload_requested = True
        self.tick.set()

    def _on_wake(self, signum: int, frame: FrameType | None) -> None:
        self.tick.set()

    def reload(self) -> bool:
        """Re-read station.toml; keep the running configuration when the new one is invalid."""
        try:
            new = load_config(self.config_path, StationConfig)
        except ConfigError as exc:
            log.error("reload_refused", error=str(exc))
            return False
        old = self.cfg
        for key in ("station_id", "spool_dir", "state_dir"):
            if getattr(new, key) != getattr(old, key):
                log.warning("reload_needs_restart", key=key)
                setattr(new, key, getattr(old, key))
        self.cfg = new
        self.loaded = self._loaded_info(new)
        self.spool.cfg = new.spool
        self.capturer.rules = new.rules
        self.capturer.configured_bytes = configured_shot_bytes(new.camera)
        if new.sensors != old.sensors:
            with self.device_lock:
                self.sensors.close()
                self.sensors = make_sensors(new.sensors)
        if new.modem != old.modem:
            with self.device_lock:
                self.modem.close()
                self.modem = make_modem(new.modem)
            self.link = self._make_link(new)
        c = new.clock
        self.clock.server, self.clock.port, self.clock.timeout_s, self.clock.tolerance_s = (
            c.sntp_server if c.enabled else None, c.sntp_port, c.timeout_s, c.tolerance_s)
        if new.upload.transport is None:
            self.uploader = None
        elif self.uploader is None:
            self.uploader = Uploader(self.spool, lambda: make_transport(self.cfg), new.upload, stop=self.stop)
        else:
            self.uploader.cfg = new.upload
        if new.schedule.capture_cron != old.schedule.capture_cron:
            self.scheduler.reschedule_job("capture", trigger=cron_trigger(new.schedule.capture_cron))
        self.scheduler.modify_job("capture", misfire_grace_time=new.schedule.misfire_grace_s)
        if new.camera != old.camera:  # last: it waits for a running shot (up to its hard timeout)
            with self.capture_lock:
                self.supervisor.camera.close()
                self.supervisor.camera = make_camera(new)
                self.supervisor.retries, self.supervisor.retry_delay_s = camera_retries(new)
        log.info("reloaded", cron=new.schedule.capture_cron)
        self.write_status()
        self.wake_upload.set()
        return True

    # ---- jobs ------------------------------------------------------------------------------------

    def capture_job(self, request_id: str | None = None, honour_rules: bool = True) -> CaptureOutcome:
        """Scheduled (or requested) capture."""
        with self.capture_lock:
            faulted_before = self.capturer.spool_write_fault is not None
            with self.device_lock:
                self.last_sensors = self.sensors.read()
            slot = datetime.now(UTC).replace(second=0, microsecond=0)
            try:
                outcome = self.capturer.capture(slot, self.last_sensors.readings, self.clock.state(),
                                                honour_rules)
            except Exception as exc:  # report and carry on: the next slot tries again
                log.error("capture_error", exc_info=True)
                outcome = CaptureOutcome("failed", f"internal: {type(exc).__name__}: {exc}")
        self.last_capture = outcome
        if outcome.result == "skipped" and outcome.reason:
            self.skips[outcome.reason] += 1
        if outcome.result == "stored":
            self.captures_stored += 1
        if self.capturer.spool_write_fault is not None and not faulted_before:
            # a full spool is news for the server now, not at the next telemetry interval
            self.scheduler.add_job(self.telemetry_job, id="telemetry-now", replace_existing=True)
        if request_id:
            write_result(self.paths, request_id, outcome.as_dict())
        self.wake_upload.set()
        self.write_status()
        return outcome

    def telemetry_job(self) -> None:
        """Read sensors and modem; queue a telemetry document for the server."""
        with self.device_lock:
            self.last_sensors = self.sensors.read()
            self.last_modem = self.modem.status().as_dict()
        try:
            doc = telemetry_document(self.status())
        except ValidationError as exc:
            log.error("telemetry_invalid", error=str(validation_to_format_error("telemetry", exc)))
            self.write_status()
            return
        stamp = doc.updated_at_utc.strftime("%Y%m%dT%H%M%SZ")
        outbox = self.spool.outbox_dir
        try:
            self.spool.write_small(outbox / f"telemetry-{self.cfg.station_id}-{stamp}.json", dump_telemetry(doc))
        except OSError as exc:  # names the file and the free space; the next document tries again
            log.error("telemetry_not_written", error=str(exc))
        old = sorted(p for p in outbox.glob("telemetry-*.json"))
        for path in old[:-OUTBOX_MAX_FILES]:
            path.unlink()
        self.write_status()

    def clock_job(self) -> None:
        """SNTP check; its result goes into every sidecar."""
        check = self.clock.check()
        if check is not None:
            state = self.clock.state()
            log.info("clock_checked", offset_s=round(check.offset_s, 4), synced=state.synced)
        elif self.clock.last_error:
            log.warning("clock_check_failed", error=self.clock.last_error)

    # ---- upload thread ---------------------------------------------------------------------------

    def _upload_loop(self) -> None:
        while not self.stop.is_set():
            try:
                self._upload_step()
            except Exception:  # the upload thread must outlive any surprise; the next round retries
                log.error("upload_loop_error", exc_info=True)
            self.wake_upload.wait(self.cfg.upload.poll_interval_s)
            self.wake_upload.clear()

    def _upload_step(self) -> None:
        uploader = self.uploader
        now = datetime.now(UTC)
        if uploader is not None and uploader.due(now) and self._has_work():
            if self.link is None or self.link.ensure_up():
                uploader.run_round(now)
        elif self.link is not None and self.cfg.upload.windows_utc and not in_window(
                now, self.cfg.upload.windows_utc) and self.link.state == "up":
            self.link.bring_down()

    def _has_work(self) -> bool:
        return bool(self.spool.captures()) or any(self.spool.outbox_dir.glob("*.json"))

    # ---- operator requests and status ------------------------------------------------------------

    def _handle_requests(self) -> None:
        for request_id, doc in pending_requests(self.paths):
            if request_id in self._taken:
                continue
            self._taken.add(request_id)
            kind = doc.get("kind")
            if kind == "capture-now":
                self.scheduler.add_job(self.capture_job, kwargs={"request_id": request_id,
                                                                 "honour_rules": not doc.get("force", False)},
                                       id=f"capture-now-{request_id}", misfire_grace_time=300)
            elif kind == "retry":
                self.wake_upload.set()
                if self.uploader is not None:
                    self.uploader.next_try_monotonic = 0.0
                    self.uploader.failures = 0
                write_result(self.paths, request_id, {"result": "ok"})
            elif kind == "reload":
                self._request_reload(request_id)
            else:
                write_result(self.paths, request_id, {"result": "error", "reason": f"unknown request {kind!r}"})

    def status(self, running: bool = True) -> dict[str, Any]:
        """Everything `station status` shows."""
        usage = self.spool.usage()
        evictions = self.spool.evictions()
        job = self.scheduler.get_job("capture") if self.scheduler.running else None
        nxt = format_utc(job.next_run_time) if job is not None and job.next_run_time else None
        clock = self.clock.state()
        return {
            "station_id": self.cfg.station_id, "pid": os.getpid(), "running": running,
            "updated_at_utc": format_utc(datetime.now(UTC)),
            "last_capture": self.last_capture.as_dict() if self.last_capture else None,
            "captures_stored": self.captures_stored,
            "skipped": dict(self.skips),
            "queue": {"count": usage.count, "bytes": usage.queued_bytes, "free_bytes": usage.free_bytes,
                      "quota_bytes": usage.quota_bytes, "fraction": round(usage.fraction, 4)},
            "evictions": len(evictions),
            "evicted_recent": evictions[-20:],
            "sensors": {**self.last_sensors.readings.model_dump(), "ok": self.last_sensors.ok,
                        "error": self.last_sensors.error},
            "modem": self.last_modem,
            "link": self.link.state if self.link else None,
            # offset null = never checked (a 0.0 would read as a perfect clock)
            "clock": {"offset_s": clock.offset_s if self.clock.last is not None else None, "synced": clock.synced,
                      "source": clock.source, "error": self.clock.last_error},
            "next_capture_utc": nxt,
            "upload": self.uploader.status() if self.uploader else None,
            "camera_lost": self.supervisor.lost,
            "spool_write": self.capturer.spool_write_fault,
            "main_loop_longest_pause_s": round(self.longest_pause_s, 3),
            "config": self.loaded,
        }

    def write_status(self, running: bool = True) -> None:
        """Refresh status.json (and drop request answers nobody collected within an hour)."""
        cutoff = time.time() - 3600
        for path in self.paths.requests.glob("*.result.json"):
            with contextlib.suppress(FileNotFoundError):
                if path.stat().st_mtime < cutoff:
                    path.unlink()
        try:
            write_status(self.paths, self.status(running))
        except OSError as exc:
            log.error("status_not_written", error=str(exc))


TELEMETRY_TYPED = ("station_id", "updated_at_utc", "sensors", "modem", "clock", "queue", "spool_write")


def telemetry_document(status: dict[str, Any]) -> TelemetryDocument:
    """The status as the telemetry document the server reads (the untyped rest under `details`)."""
    typed = {key: status[key] for key in TELEMETRY_TYPED if key in status}
    rest = {k: v for k, v in status.items() if k not in TELEMETRY_TYPED}
    if isinstance(rest.get("config"), dict):  # the whole configuration stays on the box (GSM bytes)
        rest["config"] = {k: v for k, v in rest["config"].items() if k != "running"}
    details = json.loads(json.dumps(rest, default=str))
    return TelemetryDocument.model_validate({**typed, "details": details})
