"""`station check`: one test per part of the box, each OK / FAIL / SKIP with the fix a technician can apply."""

from __future__ import annotations

import os
import stat
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from shared.config.station import SftpTransportConfig, StationConfig
from shared.wire import ClockState, SensorReadings
from station.clock import SntpError, sntp_query
from station.config_files import missing_files
from station.control import Paths, daemon_pid, read_status, submit_request, wait_result
from station.estimate import configured_shot_bytes
from station.hardware.camera.base import CameraFault
from station.spool import Spool

MB = 1_000_000


@dataclass(frozen=True)
class CheckResult:
    """One line of `station check`."""

    item: str
    state: str  # "OK" | "FAIL" | "SKIP"
    detail: str
    fix: str | None = None

    def line(self) -> str:
        """'OK    camera   ...' with the fix after an arrow on failures."""
        fix = f"  -> fix: {self.fix}" if self.fix and self.state == "FAIL" else ""
        return f"{self.state:<5} {self.item:<10} {self.detail}{fix}"

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return {"item": self.item, "state": self.state, "detail": self.detail, "fix": self.fix}


def ok(item: str, detail: str) -> CheckResult:
    """A passed check."""
    return CheckResult(item, "OK", detail)


def fail(item: str, detail: str, fix: str) -> CheckResult:
    """A failed check with its fix."""
    return CheckResult(item, "FAIL", detail, fix)


_CAMERA_FIX = {
    "not_found": "check that the camera is on, its USB cable plugged and `gphoto2 --auto-detect` lists it",
    "usb": "re-plug the USB cable or power-cycle the camera; check the udev rule gives the group plugdev access",
    "busy": "another program holds the camera (a desktop automounter, a second gphoto2): stop it",
    "timeout": "power-cycle the camera; if shots are slow raise camera.capture_timeout_s",
    "io": "power-cycle the camera; check the USB cable",
    "disk_full": "free space on the spool volume",
}


class Checker:
    """Runs the checks for one configuration (the daemon, when running, does the camera shot and the upload)."""

    def __init__(self, cfg: StationConfig, receipt_wait_s: float = 120.0) -> None:
        self.cfg = cfg
        self.paths = Paths(cfg.state_dir)
        self.spool = Spool(cfg.spool_dir, cfg.spool)
        self.pid = daemon_pid(self.paths)
        self.receipt_wait_s = receipt_wait_s
        self.capture_id: str | None = None

    def run(self, on_result: Callable[[CheckResult], None] | None = None) -> list[CheckResult]:
        """Every check in the order a technician fixes things; on_result sees each as soon as it is done."""
        steps: list[Callable[[], CheckResult]] = [self.files, self.spool_space, self.clock, self.sensors,
                                                  self.modem, self.camera, self.host_key, self.upload]
        out = []
        for step in steps:
            try:
                out.append(step())
            except Exception as exc:  # one broken part must not hide the others
                out.append(fail(step.__name__.replace("_", " "), f"{type(exc).__name__}: {exc}",
                                "see `slopewatch station logs` and the message"))
            if on_result is not None:
                on_result(out[-1])
        return out

    # ---- the items ------------------------------------------------------------------------------

    def files(self) -> CheckResult:
        """Key files, known_hosts, serial ports named in station.toml exist (and the key is private)."""
        problems = missing_files(self.cfg)
        transport = self.cfg.upload.transport
        if isinstance(transport, SftpTransportConfig) and Path(transport.key_file).exists():
            mode = stat.S_IMODE(Path(transport.key_file).stat().st_mode)
            if mode & 0o077:
                problems.append(f"key 'upload.transport.key_file': {transport.key_file} is readable by others "
                                f"(mode {mode:o})")
        if problems:
            return fail("files", "; ".join(problems),
                        "put the file there (private key: chmod 600, owner slopewatch) or correct the key with "
                        "`slopewatch station config set KEY VALUE`")
        return ok("files", "every key file, known_hosts and serial port named in station.toml exists")

    def spool_space(self) -> CheckResult:
        """Room for the next shots on the spool volume."""
        usage = self.spool.usage()
        need = configured_shot_bytes(self.cfg.camera)
        detail = (f"{usage.count} queued ({usage.queued_bytes / MB:.1f} MB of {usage.quota_bytes / MB:.1f} MB quota), "
                  f"{usage.free_bytes / MB:.1f} MB free on {self.spool.root}, a shot needs ~{need / MB:.1f} MB")
        if not os.access(self.spool.queue_dir, os.W_OK):
            return fail("spool", f"{self.spool.queue_dir} is not writable by this user",
                        "run the check as the daemon's user or root (sudo)")
        if usage.free_bytes - need < self.cfg.spool.min_free_bytes or usage.queued_bytes + need > usage.quota_bytes:
            return fail("spool", detail, "let the queue upload, free space on the volume, or change spool.quota_bytes"
                                         " / spool.min_free_bytes")
        return ok("spool", detail)

    def clock(self) -> CheckResult:
        """SNTP offset against the configured server."""
        c = self.cfg.clock
        if not c.enabled:
            return CheckResult("clock", "SKIP", "clock.enabled = false: sidecars say synced=false")
        try:
            check = sntp_query(c.sntp_server, c.sntp_port, c.timeout_s)
        except SntpError as exc:
            return fail("clock", str(exc), f"bring the link up and check clock.sntp_server ({c.sntp_server}) "
                                           "answers on UDP 123")
        detail = f"offset {check.offset_s:+.3f} s from {c.sntp_server} (tolerance {c.tolerance_s} s)"
        if abs(check.offset_s) > c.tolerance_s:
            return fail("clock", detail, "set the clock (sudo date -s ... or chronyc makestep) and check the RTC "
                                         "battery")
        return ok("clock", detail)

    def sensors(self) -> CheckResult:
        """One reading from the sensor board (the daemon's last one while it runs: it holds the port)."""
        if self.cfg.sensors.type == "none":
            return CheckResult("sensors", "SKIP", "sensors.type = none")
        if self.pid is not None:
            status = read_status(self.paths) or {}
            sensors = status.get("sensors") or {}
            detail = f"daemon's last reading at {status.get('updated_at_utc')}: " + _readings(sensors)
            if sensors.get("ok"):
                return ok("sensors", detail)
            return fail("sensors", f"{detail}; error: {sensors.get('error')}",
                        f"check the board's power and cable on sensors.port ({self.cfg.sensors.port})")
        from station.devices import make_sensors

        board = make_sensors(self.cfg.sensors)
        try:
            got = board.read()
        finally:
            board.close()
        if got.ok:
            return ok("sensors", _readings(got.readings.model_dump()))
        return fail("sensors", f"no reading: {got.error}",
                    f"check the board's power and cable on sensors.port ({self.cfg.sensors.port}) and "
                    f"sensors.baud ({self.cfg.sensors.baud})")

    def modem(self) -> CheckResult:
        """Signal and registration (the daemon's last answer while it runs)."""
        if self.cfg.modem.type == "none":
            return CheckResult("modem", "SKIP", "modem.type = none (wired network)")
        if self.pid is not None:
            got: dict[str, Any] = (read_status(self.paths) or {}).get("modem") or {}
        else:
            from station.devices import make_modem

            modem = make_modem(self.cfg.modem)
            try:
                got = modem.status().as_dict()
            finally:
                modem.close()
        detail = f"signal {got.get('rssi_dbm')} dBm (csq {got.get('csq')}), {got.get('registration')}, " \
                 f"operator {got.get('operator')}"
        if not got.get("ok") or got.get("registration") not in ("home", "roaming"):
            return fail("modem", f"{detail}; error: {got.get('error')}",
                        f"check modem.port ({self.cfg.modem.port}), the SIM (PIN off, credit) and the antenna")
        return ok("modem", detail)

    def camera(self) -> CheckResult:
        """A real shot now (through the daemon when it runs: it owns the camera); it is queued like any."""
        if self.pid is not None:
            request_id = submit_request(self.paths, "capture-now", command="check", force=True)
            wait = self.cfg.camera.capture_timeout_s * 3 + 30
            result = wait_result(self.paths, request_id, wait)
            if result is None:
                return fail("camera", f"the daemon gave no answer within {wait:g} s",
                            "see `slopewatch station logs --since 10m`")
            if result.get("result") != "stored":
                kind = str(result.get("reason") or "").split(":")[0]
                return fail("camera", f"shot {result.get('result')}: {result.get('reason')} "
                                      f"(steps: {', '.join(result.get('steps') or [])})",
                            _CAMERA_FIX.get(kind, "see `slopewatch station logs --since 10m`"))
            self.capture_id = result.get("capture_id")
            return ok("camera", f"shot stored as {self.capture_id}")
        return self._shoot_here()

    def _shoot_here(self) -> CheckResult:
        from station.capture import Capturer
        from station.devices import make_camera
        from station.hardware.camera.supervisor import CaptureSupervisor

        camera = make_camera(self.cfg)
        try:  # no retries: a check shows the first fault; the escalation is the daemon's
            capturer = Capturer(self.cfg.station_id, CaptureSupervisor(camera, 0, 0.0, escalate=False), self.spool,
                                self.cfg.rules, configured_shot_bytes(self.cfg.camera))
            started = time.monotonic()
            outcome = capturer.capture(datetime.now(UTC), SensorReadings(), ClockState(offset_s=0.0, synced=False),
                                       honour_rules=False)
        except CameraFault as exc:
            return fail("camera", str(exc), _CAMERA_FIX.get(exc.kind, "see the message"))
        finally:
            camera.close()
        if outcome.result != "stored":
            kind = str(outcome.reason or "").split(":")[0]
            return fail("camera", f"shot {outcome.result}: {outcome.reason}",
                        _CAMERA_FIX.get(kind, "see the message"))
        self.capture_id = outcome.capture_id
        size = next((q.byte_size for q in self.spool.captures() if q.capture_id == outcome.capture_id), 0)
        return ok("camera", f"shot {outcome.capture_id}: {size / MB:.1f} MB in {time.monotonic() - started:.1f} s")

    def host_key(self) -> CheckResult:
        """The server's host key is pinned in known_hosts and matches what the server shows."""
        transport = self.cfg.upload.transport
        if not isinstance(transport, SftpTransportConfig):
            return CheckResult("host key", "SKIP", "not an SFTP transport")
        import paramiko

        name = transport.host if transport.port == 22 else f"[{transport.host}]:{transport.port}"
        keyscan = f"ssh-keyscan -p {transport.port} {transport.host} >> {transport.known_hosts_file}"
        try:
            known = paramiko.HostKeys(transport.known_hosts_file)
        except (OSError, paramiko.SSHException) as exc:
            return fail("host key", f"cannot read {transport.known_hosts_file}: {exc}",
                        f"{keyscan} (compare the fingerprint with the server's admin)")
        pinned = known.lookup(name)
        if not pinned:
            return fail("host key", f"{transport.known_hosts_file} has no key for {name}",
                        f"{keyscan} (compare the fingerprint with the server's admin)")
        import socket

        try:
            with socket.create_connection((transport.host, transport.port), timeout=transport.timeout_s) as sock:
                link = paramiko.Transport(sock)
                try:
                    link.start_client(timeout=transport.timeout_s)
                    shown = link.get_remote_server_key()
                finally:
                    link.close()
        except (OSError, paramiko.SSHException) as exc:
            return fail("host key", f"cannot reach {transport.host}:{transport.port}: {exc}",
                        "bring the link up (modem, APN) and check upload.transport.host/port")
        want = pinned.get(shown.get_name())
        if want is None or want.asbytes() != shown.asbytes():
            return fail("host key", f"{transport.host} shows a {shown.get_name()} key that is not the pinned one",
                        "do not connect: ask the server's admin whether the key changed, then replace the line in "
                        f"{transport.known_hosts_file}")
        return ok("host key", f"{shown.get_name()} key of {name} matches {transport.known_hosts_file}")

    def upload(self) -> CheckResult:
        """The check shot reaches the server and its receipt comes back (the daemon uploads when it runs)."""
        if self.cfg.upload.transport is None:
            return CheckResult("upload", "SKIP", "upload.transport is not configured")
        if self.capture_id is None:
            return CheckResult("upload", "SKIP", "no check shot to upload (see camera)")
        from station.devices import make_transport
        from station.uploader import Uploader

        uploader = None if self.pid is not None else Uploader(self.spool, lambda: make_transport(self.cfg),
                                                              self.cfg.upload)
        started = time.monotonic()
        last_error: str | None = None
        while time.monotonic() - started < self.receipt_wait_s:
            if uploader is not None:
                result = uploader.run_round()
                last_error = result.error or last_error
                if self.capture_id in result.confirmed:
                    break
            if self.capture_id not in {q.capture_id for q in self.spool.captures()}:
                break
            time.sleep(1.0 if uploader is None else 2.0)
        else:
            state = self.spool.state(self.capture_id)
            why = last_error or state.get("last_error") or ("sent, no receipt yet" if state.get("sent_at_utc")
                                                            else "not sent")
            return fail("upload", f"no receipt for {self.capture_id} within {self.receipt_wait_s:g} s: {why}",
                        "check the link, upload.windows_utc, the server's ingest (`slopewatch server status`), "
                        "or wait longer with --receipt-wait-s")
        return ok("upload", f"{self.capture_id} sent and receipted in {time.monotonic() - started:.1f} s")


def _readings(values: dict[str, Any]) -> str:
    parts = [f"{label} {values[key]}{unit}" for key, label, unit in (
        ("battery_v", "battery", " V"), ("box_temperature_c", "box", " degC"),
        ("camera_temperature_c", "camera", " degC"), ("humidity_pct", "humidity", " %"))
        if values.get(key) is not None]
    return ", ".join(parts) or "no values"
