"""The Modem interface (signal, registration, operator, clock, reset) and parsers of AT replies."""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass
from typing import Any


class ModemError(Exception):
    """The modem did not answer or answered ERROR."""


@dataclass(frozen=True)
class ModemStatus:
    """What telemetry reports about the GSM side."""

    ok: bool
    csq: int | None = None
    rssi_dbm: int | None = None
    registration: str | None = None
    operator: str | None = None
    modem_clock: str | None = None
    error: str | None = None

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return asdict(self)


_REG = {0: "not_registered", 1: "home", 2: "searching", 3: "denied", 4: "unknown", 5: "roaming"}


def parse_csq(line: str) -> tuple[int | None, int | None]:
    """'+CSQ: 18,99' -> (18, -77 dBm); 99 means unknown (3GPP TS 27.007 8.5)."""
    match = re.match(r"\+CSQ:\s*(\d+),(\d+)", line)
    if not match:
        raise ModemError(f"bad CSQ reply {line!r}")
    value = int(match.group(1))
    if value == 99:
        return None, None
    return value, -113 + 2 * value


def parse_creg(line: str) -> str:
    """'+CREG: 0,1' -> 'home'."""
    match = re.match(r"\+CREG:\s*\d+,(\d+)", line)
    if not match:
        raise ModemError(f"bad CREG reply {line!r}")
    return _REG.get(int(match.group(1)), "unknown")


def parse_cops(line: str) -> str | None:
    """'+COPS: 0,0,"Swisscom"' -> 'Swisscom'; no operator -> None."""
    match = re.match(r'\+COPS:\s*\d+(?:,\d+,"([^"]*)")?', line)
    if not match:
        raise ModemError(f"bad COPS reply {line!r}")
    return match.group(1)


def parse_cclk(line: str) -> str | None:
    """'+CCLK: "26/12/12,10:05:00+04"' -> '26/12/12,10:05:00+04' (zone in quarter hours)."""
    match = re.match(r'\+CCLK:\s*"([^"]+)"', line)
    return match.group(1) if match else None


class Modem(ABC):
    """A GSM modem."""

    @abstractmethod
    def status(self) -> ModemStatus:
        """Signal, registration, operator and clock; never raises."""

    @abstractmethod
    def reset(self) -> bool:
        """Restart the radio (AT+CFUN=1,1)."""

    def close(self) -> None:  # noqa: B027 - optional hook, most devices need nothing
        """Release the port."""


class NoModem(Modem):
    """No modem fitted (wired network)."""

    def status(self) -> ModemStatus:
        """Nothing to report."""
        return ModemStatus(ok=False, error="no modem configured")

    def reset(self) -> bool:
        """Nothing to reset."""
        return False


class FakeModem(Modem):
    """A modem with fixed good signal (demo)."""

    def __init__(self, csq: int = 20) -> None:
        self.csq = csq
        self.resets = 0

    def status(self) -> ModemStatus:
        """Fixed values."""
        return ModemStatus(ok=True, csq=self.csq, rssi_dbm=-113 + 2 * self.csq, registration="home",
                           operator="FAKE")

    def reset(self) -> bool:
        """Count resets."""
        self.resets += 1
        return True
