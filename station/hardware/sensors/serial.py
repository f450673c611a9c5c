"""The sensor board on a serial line (pyserial): request, read lines until a valid one or the timeout."""

from __future__ import annotations

import contextlib
import time

import serial

from shared.log import get_logger
from shared.wire import SensorReadings
from station.hardware.sensors.base import SensorBoard, SensorError, SensorStatus, parse_line

log = get_logger("station.sensors")


class SerialSensorBoard(SensorBoard):
    """Sends READ and skips garbage until a checksummed line arrives; reopens the port after errors."""

    def __init__(self, port: str, baud: int = 115200, timeout_s: float = 2.0) -> None:
        self.port = port
        self.baud = baud
        self.timeout_s = timeout_s
        self._serial: serial.Serial | None = None
        self.lost = False

    def _open(self) -> serial.Serial:
        if self._serial is None:
            self._serial = serial.Serial(self.port, self.baud, timeout=min(0.5, self.timeout_s), exclusive=True)
        return self._serial

    def read(self) -> SensorStatus:
        """One reading within timeout_s."""
        try:
            line = self._request()
        except (SensorError, serial.SerialException, OSError) as exc:
            self.close()
            if not self.lost:
                log.warning("sensors_lost", port=self.port, error=str(exc))
                self.lost = True
            return SensorStatus(SensorReadings(), ok=False, error=str(exc))
        if self.lost:
            log.info("sensors_back", port=self.port)
            self.lost = False
        return SensorStatus(line, ok=True)

    def _request(self) -> SensorReadings:
        port = self._open()
        port.reset_input_buffer()
        port.write(b"READ\r\n")
        deadline = time.monotonic() + self.timeout_s
        skipped = 0
        while time.monotonic() < deadline:
            raw = port.readline()
            if not raw:
                continue
            try:
                _, readings = parse_line(raw.decode("ascii", errors="replace"))
                return readings
            except SensorError:
                skipped += 1
        raise SensorError(f"no valid line within {self.timeout_s:g} s ({skipped} garbage lines)")

    def close(self) -> None:
        """Close the port (reopened on the next read)."""
        if self._serial is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                self._serial.close()
            self._serial = None
