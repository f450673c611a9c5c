"""A GSM modem on a serial line speaking AT commands (pyserial), and the data-link watchdog with backoff."""

from __future__ import annotations

import subprocess
import time

import serial

from shared.log import get_logger
from station.hardware.modem.base import Modem, ModemError, ModemStatus, parse_cclk, parse_cops, parse_creg, parse_csq
from station.hardware.serial_line import SerialLine

log = get_logger("station.modem")
_FINAL = ("OK", "ERROR")


class AtModem(SerialLine, Modem):
    """AT, ATE0 on open; AT+CSQ, AT+CREG?, AT+COPS?, AT+CCLK? for status; AT+CFUN=1,1 to reset."""

    def __init__(self, port: str, baud: int = 115200, timeout_s: float = 2.0) -> None:
        super().__init__(port, baud, timeout_s, log, "modem")

    def _on_open(self) -> None:
        self.command("AT")
        self.command("ATE0")

    def command(self, cmd: str, timeout_s: float | None = None) -> list[str]:
        """Send one command; return the reply lines before OK; raise ModemError on ERROR or silence."""
        port = self._open()
        port.reset_input_buffer()
        port.write(cmd.encode("ascii") + b"\r")
        deadline = time.monotonic() + (timeout_s or self.timeout_s)
        lines: list[str] = []
        while time.monotonic() < deadline:
            raw = port.readline()
            if not raw:
                continue
            line = raw.decode("ascii", errors="replace").strip()
            if not line or line == cmd:  # blank or our own echo (before ATE0 takes effect)
                continue
            if line == "OK":
                return lines
            if line == "ERROR" or line.startswith(("+CME ERROR", "+CMS ERROR")):
                raise ModemError(f"{cmd}: {line}")
            lines.append(line)
        raise ModemError(f"{cmd}: no answer within {timeout_s or self.timeout_s:g} s")

    def _reply(self, cmd: str, prefix: str) -> str:
        for line in self.command(cmd):
            if line.startswith(prefix):
                return line
        raise ModemError(f"{cmd}: no {prefix} line")

    def status(self) -> ModemStatus:
        """Query signal, registration, operator and clock."""
        try:
            csq, rssi = parse_csq(self._reply("AT+CSQ", "+CSQ"))
            registration = parse_creg(self._reply("AT+CREG?", "+CREG"))
            operator = parse_cops(self._reply("AT+COPS?", "+COPS"))
            try:
                clock = parse_cclk(self._reply("AT+CCLK?", "+CCLK"))
            except ModemError:
                clock = None
        except (ModemError, serial.SerialException, OSError) as exc:
            self._failed(exc)
            return ModemStatus(ok=False, error=str(exc))
        self._succeeded()
        return ModemStatus(ok=True, csq=csq, rssi_dbm=rssi, registration=registration, operator=operator,
                           modem_clock=clock)

    def reset(self) -> bool:
        """Full functionality reset; the port is reopened afterwards."""
        try:
            self.command("AT+CFUN=1,1", timeout_s=max(self.timeout_s, 10.0))
            ok = True
        except (ModemError, serial.SerialException, OSError) as exc:
            log.warning("modem_reset_failed", error=str(exc))
            ok = False
        self.close()
        return ok


class LinkManager:
    """Keeps the data link up: check command, bring-up command, exponential backoff, modem reset."""

    def __init__(self, modem: Modem, up: list[str] | None, down: list[str] | None, check: list[str] | None,
                 backoff_initial_s: float, backoff_max_s: float, reset_after_failures: int = 3) -> None:
        self.modem = modem
        self.up_cmd, self.down_cmd, self.check_cmd = up, down, check
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.reset_after = reset_after_failures
        self.failures = 0
        self.next_try = 0.0
        self.state = "unknown"

    def _run(self, argv: list[str]) -> bool:
        try:
            return subprocess.run(argv, capture_output=True, timeout=120, check=False).returncode == 0
        except (OSError, subprocess.TimeoutExpired) as exc:
            log.warning("link_command_failed", argv=" ".join(argv), error=str(exc))
            return False

    def is_up(self) -> bool:
        """True when the check command succeeds (no check command: assume up)."""
        return True if self.check_cmd is None else self._run(self.check_cmd)

    def ensure_up(self, now: float | None = None) -> bool:
        """Bring the link up if needed, respecting the backoff; return whether it is up."""
        now = time.monotonic() if now is None else now
        if self.is_up():
            if self.state != "up":
                log.info("link_up", after_failures=self.failures)
            self.state, self.failures = "up", 0
            return True
        if now < self.next_try:
            return False
        if self.state == "up":
            log.warning("link_down")
        self.state = "down"
        if self.up_cmd is not None and self._run(self.up_cmd) and self.is_up():
            log.info("link_up", after_failures=self.failures)
            self.state, self.failures = "up", 0
            return True
        self.failures += 1
        if self.failures % self.reset_after == 0:
            self.modem.reset()
        delay = min(self.backoff_max_s, self.backoff_initial_s * 2 ** (self.failures - 1))
        self.next_try = now + delay
        log.warning("link_retry_later", failures=self.failures, delay_s=delay)
        return False

    def bring_down(self) -> None:
        """Drop the link (outside upload windows, to save energy)."""
        if self.down_cmd is not None:
            self._run(self.down_cmd)
        self.state = "down"
