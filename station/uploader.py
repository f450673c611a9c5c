"""Resumable upload of spooled captures over any Transport, receipts, windows and a bandwidth cap.

Per file: write NAME.part, resuming from the server's contiguous prefix after a cut (its tail is compared
with the local bytes and cut back to what matches), fsync, check the size, rename to NAME. The picture goes
first, its sidecar last (the server treats the sidecar as "complete"). The local copy is deleted only when
receipts/<capture_id>.json carries the same sha256 (shared/wire.py Receipt).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from shared.config.station import UploadSection
from shared.errors import FormatError
from shared.log import get_logger
from shared.wire import RECEIPT_DIR, TELEMETRY_DIR, parse_receipt, receipt_name
from station.spool import QueuedCapture, Spool
from station.transport import Transport, TransportError

log = get_logger("station.uploader")

TAIL_WINDOW_BYTES = 65536


class UploadAbandoned(Exception):
    """The daemon is stopping; the .part stays on the server for the next resume."""


class RateLimiter:
    """Token bucket in bytes per second (None = unlimited)."""

    def __init__(self, bytes_per_s: int | None, stop: threading.Event | None = None) -> None:
        self.rate = bytes_per_s
        self.stop = stop or threading.Event()
        self._tokens = float(bytes_per_s or 0)
        self._last = time.monotonic()
        self.total = 0  # every byte handed to the link, including those lost in a cut

    def consume(self, n: int) -> None:
        """Wait until n bytes may be sent, and count them."""
        self.total += n
        if self.rate is None:
            return
        while True:
            now = time.monotonic()
            self._tokens = min(float(self.rate), self._tokens + (now - self._last) * self.rate)
            self._last = now
            if self._tokens >= n or self._tokens >= self.rate:
                self._tokens -= n
                return
            if self.stop.wait((min(n, self.rate) - self._tokens) / self.rate):
                return


def in_window(now_utc: datetime, windows: list[str]) -> bool:
    """True when now falls in one of the 'HH:MM-HH:MM' UTC windows (empty list = always; may wrap midnight)."""
    if not windows:
        return True
    minute = now_utc.hour * 60 + now_utc.minute
    for window in windows:
        start_s, end_s = window.split("-")
        start = int(start_s[:2]) * 60 + int(start_s[3:])
        end = int(end_s[:2]) * 60 + int(end_s[3:])
        if (start <= minute < end) if start <= end else (minute >= start or minute < end):
            return True
    return False


def matching_prefix(transport: Transport, part: str, local: Path, part_size: int, local_size: int) -> int:
    """Length of the server's .part prefix that equals the local file, checked tail-first by windows."""
    end = min(part_size, local_size)
    with open(local, "rb") as handle:
        while end > 0:
            start = max(0, end - TAIL_WINDOW_BYTES)
            handle.seek(start)
            if transport.read(part, start, end - start) == handle.read(end - start):
                return end
            end = start
    return 0


def send_file(transport: Transport, local: Path, remote: str, limiter: RateLimiter,
              stop: threading.Event, chunk_bytes: int = 32768,
              progress: Callable[[int, int], None] | None = None) -> int:
    """Upload one file resumably; return the payload bytes sent over the link this time.

    `progress(done_bytes, total_bytes)` is called after each chunk (done counts the resumed prefix too).
    """
    local_size = local.stat().st_size
    if transport.size(remote) == local_size and matching_prefix(transport, remote, local, local_size,
                                                                  local_size) == local_size:
        return 0
    part = remote + ".part"
    part_size = transport.size(part)
    offset = 0
    if part_size:
        offset = matching_prefix(transport, part, local, part_size, local_size)
        if offset != part_size:
            transport.truncate(part, offset)
            log.info("part_truncated", file=remote, from_bytes=part_size, to_bytes=offset)
        if offset:
            log.info("resume", file=remote, offset=offset, size=local_size)
    sent = 0
    writer = transport.open_write(part, offset)
    try:
        with open(local, "rb") as handle:
            handle.seek(offset)
            while chunk := handle.read(chunk_bytes):
                if stop.is_set():
                    raise UploadAbandoned(remote)
                limiter.consume(len(chunk))
                writer.write(chunk)
                sent += len(chunk)
                if progress is not None:
                    progress(offset + sent, local_size)
        writer.fsync()
    finally:
        with contextlib.suppress(TransportError):
            writer.close()
    got = transport.size(part)
    if got != local_size:
        raise TransportError(f"{part}: server holds {got} bytes, expected {local_size}")
    transport.rename(part, remote)
    return sent


@dataclass
class RoundResult:
    """What one upload round did."""

    uploaded: list[str] = field(default_factory=list)
    confirmed: list[str] = field(default_factory=list)
    quarantined: list[str] = field(default_factory=list)
    telemetry_sent: int = 0
    bytes_sent: int = 0
    error: str | None = None


class Uploader:
    """Moves the spool to the server in rounds; keeps counters for status and benches."""

    def __init__(self, spool: Spool, transport_factory: Callable[[], Transport], cfg: UploadSection,
                 stop: threading.Event | None = None) -> None:
        self.spool = spool
        self.factory = transport_factory
        self.cfg = cfg
        self.stop = stop or threading.Event()
        self.bytes_sent_total = 0
        self.last_error: str | None = None
        self.last_success_utc: str | None = None
        self.failures = 0
        self.next_try_monotonic = 0.0
        self.current: dict[str, Any] | None = None  # the file on the link right now (status: progress, rate)

    def backoff_s(self) -> float:
        """Delay before the next try after consecutive failures (exponential, capped)."""
        if self.failures == 0:
            return 0.0
        return float(min(self.cfg.backoff_max_s, self.cfg.backoff_initial_s * 2 ** (self.failures - 1)))

    def due(self, now_utc: datetime) -> bool:
        """True when a round should run now (window open, backoff elapsed)."""
        return in_window(now_utc, self.cfg.windows_utc) and time.monotonic() >= self.next_try_monotonic

    def run_round(self, now_utc: datetime | None = None) -> RoundResult:
        """Check receipts, send what is pending, send telemetry; never raises for link trouble."""
        now_utc = now_utc or datetime.now(UTC)
        result = RoundResult()
        limiter = RateLimiter(self.cfg.bandwidth_limit_bytes_s, self.stop)
        transport = self.factory()
        try:
            transport.connect()
            self._check_receipts(transport, result)
            for capture in self.spool.captures():
                if self.stop.is_set():
                    break
                if capture.capture_id in result.confirmed or not self._needs_send(capture, now_utc):
                    continue
                self._send_capture(transport, capture, limiter, result, now_utc)
            self._send_telemetry(transport, limiter, result)
            self.failures = 0
            self.last_error = None
            self.last_success_utc = now_utc.strftime("%Y-%m-%dT%H:%M:%SZ")
        except UploadAbandoned as exc:
            log.info("upload_abandoned", file=str(exc))
            result.error = "abandoned"
        except (TransportError, OSError, EOFError) as exc:
            self.failures += 1
            self.last_error = str(exc)
            result.error = str(exc)
            log.warning("upload_failed", error=str(exc), retry_in_s=round(self.backoff_s(), 1))
        finally:
            transport.close()
            self.spool.ensure_reserve()  # set bookkeeping room aside again once the queue has drained
            self.next_try_monotonic = time.monotonic() + self.backoff_s()
            result.bytes_sent = limiter.total
            self.bytes_sent_total += limiter.total
        return result

    def _needs_send(self, capture: QueuedCapture, now_utc: datetime) -> bool:
        state = self.spool.state(capture.capture_id)
        if state["quarantined"]:
            return False
        sent = state["sent_at_utc"]
        if sent is None:
            return True
        age = (now_utc - datetime.fromisoformat(sent.replace("Z", "+00:00"))).total_seconds()
        return age >= self.cfg.receipt_wait_s

    def _check_receipts(self, transport: Transport, result: RoundResult) -> None:
        names = set(transport.listdir(RECEIPT_DIR))
        for capture in self.spool.captures():
            if f"{capture.capture_id}.json" not in names:
                continue
            data = transport.read_small(receipt_name(capture.capture_id))
            if data is None:
                continue
            try:
                receipt = parse_receipt(data, receipt_name(capture.capture_id))
            except FormatError as exc:
                log.warning("bad_receipt", capture_id=capture.capture_id, error=str(exc))
                continue
            if receipt.capture_id != capture.capture_id:
                continue
            if receipt.confirms(capture.sha256):
                self.spool.remove(capture)
                result.confirmed.append(capture.capture_id)
                log.info("confirmed", capture_id=capture.capture_id, status=receipt.status)
            elif receipt.status == "quarantined" and receipt.sha256 == capture.sha256:
                self.spool.set_state(capture.capture_id, quarantined=True, reason=receipt.reason)
                result.quarantined.append(capture.capture_id)
                log.warning("quarantined_by_server", capture_id=capture.capture_id, reason=receipt.reason)
            elif receipt.sha256 != capture.sha256 and not self.spool.state(capture.capture_id)["resend_clean"]:
                # the server got other bytes (damaged in transit): send again from zero, not from a prefix
                self.spool.set_state(capture.capture_id, resend_clean=True, sent_at_utc=None)
                log.warning("receipt_sha_mismatch", capture_id=capture.capture_id, server_sha256=receipt.sha256)

    def _send_capture(self, transport: Transport, capture: QueuedCapture, limiter: RateLimiter,
                      result: RoundResult, now_utc: datetime) -> None:
        state = self.spool.set_state(capture.capture_id, attempts=self.spool.state(capture.capture_id)
                                     ["attempts"] + 1)
        try:
            if state.get("resend_clean"):
                for name in (capture.file_name, capture.file_name + ".part", capture.sidecar_path.name,
                             capture.sidecar_path.name + ".part"):
                    transport.remove(name)
                transport.remove(receipt_name(capture.capture_id))
            for local in (capture.image_path, capture.sidecar_path):
                started, first = time.monotonic(), [-1]

                def progress(done: int, total: int, name: str = local.name, t0: float = started,
                             first: list[int] = first) -> None:
                    if first[0] < 0:
                        first[0] = done  # the resumed prefix does not count towards the rate
                    elapsed = max(time.monotonic() - t0, 1e-3)
                    self.current = {"capture_id": capture.capture_id, "file": name, "done_bytes": done,
                                    "total_bytes": total, "rate_bytes_s": round((done - first[0]) / elapsed, 1),
                                    "started_utc": datetime.fromtimestamp(time.time() - elapsed, UTC)
                                    .strftime("%Y-%m-%dT%H:%M:%SZ")}

                send_file(transport, local, local.name, limiter, self.stop, self.cfg.chunk_bytes, progress)
        except (TransportError, OSError) as exc:
            self.spool.set_state(capture.capture_id, last_error=str(exc))
            raise
        finally:
            self.current = None
        self.spool.set_state(capture.capture_id, sent_at_utc=now_utc.strftime("%Y-%m-%dT%H:%M:%SZ"),
                             last_error=None, resend_clean=False)
        result.uploaded.append(capture.capture_id)
        log.info("uploaded", capture_id=capture.capture_id, attempt=state["attempts"])

    def _send_telemetry(self, transport: Transport, limiter: RateLimiter, result: RoundResult) -> None:
        files = sorted(p for p in self.spool.outbox_dir.glob("*.json") if not p.name.startswith("."))
        if not files:
            return
        transport.makedirs(TELEMETRY_DIR)
        for path in files:
            if self.stop.is_set():
                return
            send_file(transport, path, f"{TELEMETRY_DIR}/{path.name}", limiter, self.stop)
            path.unlink()
            result.telemetry_sent += 1

    def status(self) -> dict[str, Any]:
        """Counters for `station status` (next_retry_utc: when a failed link is tried again)."""
        wait = self.next_try_monotonic - time.monotonic()
        next_retry = (datetime.now(UTC) + timedelta(seconds=wait)).strftime("%Y-%m-%dT%H:%M:%SZ") \
            if self.failures and wait > 0 else None
        return {"last_error": self.last_error, "last_success_utc": self.last_success_utc,
                "consecutive_failures": self.failures, "bytes_sent_total": self.bytes_sent_total,
                "next_retry_utc": next_retry, "current": self.current}
