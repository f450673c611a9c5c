"""A tiny SNTP client (RFC 4330): the station clock's offset from a reference server."""

from __future__ import annotations

import socket
import struct
import time
from dataclasses import dataclass

from shared.wire import ClockState

NTP_EPOCH_OFFSET_S = 2208988800  # 1900-01-01 to 1970-01-01


class SntpError(OSError):
    """No valid answer from the SNTP server."""


def to_ntp(unix_s: float) -> tuple[int, int]:
    """Unix seconds to the NTP (seconds, fraction) pair."""
    ntp = unix_s + NTP_EPOCH_OFFSET_S
    seconds = int(ntp)
    return seconds, int((ntp - seconds) * 2**32) & 0xFFFFFFFF


def from_ntp(seconds: int, fraction: int) -> float:
    """NTP (seconds, fraction) to Unix seconds."""
    return seconds - NTP_EPOCH_OFFSET_S + fraction / 2**32


@dataclass(frozen=True)
class ClockCheck:
    """One SNTP exchange: offset = station clock minus server clock (RFC 4330 sect. 5, sign flipped)."""

    offset_s: float
    delay_s: float
    server: str
    stratum: int


def sntp_query(server: str, port: int = 123, timeout_s: float = 5.0) -> ClockCheck:
    """Ask one server; RFC 4330: t = ((T2 - T1) + (T3 - T4)) / 2, d = (T4 - T1) - (T3 - T2)."""
    request = bytearray(48)
    request[0] = (0 << 6) | (4 << 3) | 3  # LI 0, version 4, mode 3 (client)
    t1 = time.time()
    struct.pack_into("!II", request, 40, *to_ntp(t1))
    with socket.socket(socket.AF_INET6 if ":" in server else socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(timeout_s)
        try:
            sock.sendto(bytes(request), (server, port))
            data, _ = sock.recvfrom(512)
        except OSError as exc:
            raise SntpError(f"SNTP {server}:{port}: {exc}") from None
    t4 = time.time()
    if len(data) < 48:
        raise SntpError(f"SNTP {server}: short reply ({len(data)} bytes)")
    mode, stratum = data[0] & 0x7, data[1]
    if mode not in (4, 5) or stratum == 0 or stratum > 15:
        raise SntpError(f"SNTP {server}: unusable reply (mode {mode}, stratum {stratum})")
    if data[24:32] != bytes(request[40:48]):
        raise SntpError(f"SNTP {server}: originate timestamp does not match the request")
    t2 = from_ntp(*struct.unpack_from("!II", data, 32))
    t3 = from_ntp(*struct.unpack_from("!II", data, 40))
    server_minus_local = ((t2 - t1) + (t3 - t4)) / 2
    return ClockCheck(offset_s=-server_minus_local, delay_s=(t4 - t1) - (t3 - t2), server=server,
                      stratum=stratum)


class ClockWatch:
    """Keeps the last clock check for sidecars and status."""

    def __init__(self, server: str | None, port: int, timeout_s: float, tolerance_s: float) -> None:
        self.server, self.port, self.timeout_s, self.tolerance_s = server, port, timeout_s, tolerance_s
        self.last: ClockCheck | None = None
        self.last_error: str | None = None
        self.checked_monotonic: float | None = None

    def check(self) -> ClockCheck | None:
        """Query the server once; keep the result or the error."""
        if self.server is None:
            return None
        try:
            self.last = sntp_query(self.server, self.port, self.timeout_s)
            self.last_error = None
            self.checked_monotonic = time.monotonic()
        except SntpError as exc:
            self.last_error = str(exc)
        return self.last

    def state(self, max_age_s: float = 3600.0) -> ClockState:
        """The ClockState written into every sidecar (synced: recent successful check within tolerance)."""
        if self.last is None or self.checked_monotonic is None:
            return ClockState(offset_s=0.0, synced=False, source=self.server)
        fresh = time.monotonic() - self.checked_monotonic <= max_age_s and self.last_error is None
        offset = max(-86400.0, min(86400.0, self.last.offset_s))
        return ClockState(offset_s=round(offset, 6), synced=fresh and abs(offset) <= self.tolerance_s,
                          source=self.server)
