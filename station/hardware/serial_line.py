"""A serial device that is opened on first use, reopened after errors, and logs when it is lost and back."""

from __future__ import annotations

import contextlib

import serial

from shared.log import EventLogger


class SerialLine:
    """Port, baud and timeout; `lost` is True between the first failure and the next success."""

    def __init__(self, port: str, baud: int, timeout_s: float, log: EventLogger, event: str) -> None:
        self.port = port
        self.baud = baud
        self.timeout_s = timeout_s
        self.lost = False
        self._serial: serial.Serial | None = None
        self._log = log
        self._event = event

    def _open(self) -> serial.Serial:
        if self._serial is None:
            self._serial = serial.Serial(self.port, self.baud, timeout=min(0.5, self.timeout_s), exclusive=True)
            self._on_open()
        return self._serial

    def _on_open(self) -> None:
        """Hook for a greeting after the port opens."""

    def _failed(self, exc: Exception) -> None:
        """Close the port and log the loss once."""
        self.close()
        if not self.lost:
            self._log.warning(f"{self._event}_lost", port=self.port, error=str(exc))
            self.lost = True

    def _succeeded(self) -> None:
        if self.lost:
            self._log.info(f"{self._event}_back", port=self.port)
            self.lost = False

    def close(self) -> None:
        """Close the port (reopened on the next use)."""
        if self._serial is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                self._serial.close()
            self._serial = None
