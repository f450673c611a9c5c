"""The sensor board on a serial line (pyserial): request, read lines until a valid one or the timeout."""

from __future__ import annotations

import time

import serial

from shared.log import get_logger
from shared.wire import SensorReadings
from station.hardware.sensors.base import SensorBoard, SensorError, SensorStatus, parse_line
from station.hardware.serial_line import SerialLine

log = get_logger("station.sensors")


class SerialSensorBoard(SerialLine, SensorBoard):
    """Sends READ and skips garbage until a checksummed line arrives; reopens the port after errors."""

    def __init__(self, port: str, baud: int = 115200, timeout_s: float = 2.0) -> None:
        super().__init__(port, baud, timeout_s, log, "sensors")

    def read(self) -> SensorStatus:
        """One reading within timeout_s."""
        try:
            line = self._request()
        except (SensorError, serial.SerialException, OSError) as exc:
            self._failed(exc)
            return SensorStatus(SensorReadings(), ok=False, error=str(exc))
        self._succeeded()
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
