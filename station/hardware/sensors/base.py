"""The SensorBoard interface and the sensor line protocol (deploy/station/SENSOR-PROTOCOL.md).

Request `READ\\r\\n`; the board answers one line
`$SW1,<seq>,<battery_v>,<box_temperature_c>,<camera_temperature_c>,<humidity_pct>*HH\\r\\n`
where an empty field means "no valid reading" and HH is the XOR of every byte between '$' and '*' in hex.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

from shared.wire import SensorReadings

FIELDS = ("battery_v", "box_temperature_c", "camera_temperature_c", "humidity_pct")
_LIMITS = {"battery_v": (0.0, 100.0), "box_temperature_c": (-80.0, 100.0),
           "camera_temperature_c": (-80.0, 100.0), "humidity_pct": (0.0, 100.0)}


class SensorError(Exception):
    """The board gave no valid reading."""


def checksum(body: str) -> str:
    """XOR of the bytes between '$' and '*', as two upper-case hex digits."""
    value = 0
    for byte in body.encode("ascii"):
        value ^= byte
    return f"{value:02X}"


def format_line(seq: int, readings: SensorReadings) -> str:
    """One protocol line as the board sends it (used by the simulator and in docs)."""
    values = [getattr(readings, name) for name in FIELDS]
    body = "SW1," + str(seq) + "," + ",".join("" if v is None else f"{v:.2f}" for v in values)
    return f"${body}*{checksum(body)}\r\n"


def parse_line(line: str) -> tuple[int, SensorReadings]:
    """Parse and check one line; raise SensorError for garbage, a bad checksum or out-of-range values."""
    text = line.strip()
    if not text.startswith("$") or "*" not in text:
        raise SensorError(f"not a sensor line: {text[:40]!r}")
    body, _, check = text[1:].rpartition("*")
    if check.upper() != checksum(body):
        raise SensorError("checksum mismatch")
    parts = body.split(",")
    if parts[0] != "SW1" or len(parts) != 2 + len(FIELDS):
        raise SensorError(f"unknown sentence or field count: {body[:40]!r}")
    try:
        seq = int(parts[1])
    except ValueError:
        raise SensorError("bad sequence number") from None
    values: dict[str, float | None] = {}
    for name, raw in zip(FIELDS, parts[2:], strict=True):
        if raw == "":
            values[name] = None
            continue
        try:
            number = float(raw)
        except ValueError:
            raise SensorError(f"{name}: not a number: {raw!r}") from None
        low, high = _LIMITS[name]
        values[name] = number if math.isfinite(number) and low <= number <= high else None
    return seq, SensorReadings(**values)


@dataclass(frozen=True)
class SensorStatus:
    """Last reading and whether the board answered."""

    readings: SensorReadings
    ok: bool
    error: str | None = None


class SensorBoard(ABC):
    """Battery, temperatures and humidity."""

    @abstractmethod
    def read(self) -> SensorStatus:
        """One reading; never raises (ok=False and empty readings on failure)."""

    def close(self) -> None:  # noqa: B027 - optional hook, most devices need nothing
        """Release the port."""


class NoSensors(SensorBoard):
    """No board fitted: every value is None."""

    def read(self) -> SensorStatus:
        """Empty readings."""
        return SensorStatus(SensorReadings(), ok=False, error="no sensor board configured")


class FakeSensors(SensorBoard):
    """Fixed readings (tests, demo)."""

    def __init__(self, readings: SensorReadings | None = None) -> None:
        self.readings = readings or SensorReadings(battery_v=12.7, box_temperature_c=8.0,
                                                   camera_temperature_c=9.0, humidity_pct=40.0)

    def read(self) -> SensorStatus:
        """The fixed readings."""
        return SensorStatus(self.readings, ok=True)
