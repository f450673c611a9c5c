"""The local picture store: durable captures, quota and free-disk floor, rate lowering, documented eviction.

Layout under spool_dir (see deploy/station/README.md):
  queue/<capture_id>.<ext>        the picture (written first: temp -> fsync -> rename -> fsync folder)
  queue/<capture_id>.<ext>.json   its CaptureSidecar (written last; a picture counts only with its sidecar)
  state/<capture_id>.json         upload bookkeeping (attempts, sent time, quarantine)
  orphans/                        pictures found without a sidecar after a crash, or with a damaged one
                                  (kept beside it as NAME.json.damaged; never deleted, counted in status)
  outbox/                         telemetry documents waiting for upload
  evicted.jsonl                   one line per evicted picture (only with eviction = "oldest_non_reference")
  reserve                         RESERVE_BYTES set aside at start: released when the volume is full so
                                  bookkeeping and telemetry can still be written while the queue drains
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from shared.config.station import SpoolSection
from shared.errors import FormatError
from shared.fsutil import atomic_write_text, fsync_dir
from shared.log import get_logger
from shared.wire import CaptureSidecar, dump_sidecar, load_sidecar, sidecar_name

log = get_logger("station.spool")

STATE_FORMAT_VERSION = 1
TEMP_MARK = ".tmp-"
PENDING_SUFFIX = ".pending"
DAMAGED_SUFFIX = ".damaged"
RESERVE_NAME = "reserve"
RESERVE_BYTES = 1 << 20  # ~300 bookkeeping files or telemetry documents
FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})


def is_disk_full(exc: BaseException) -> bool:
    """True for 'no space left' and 'quota exceeded' errors."""
    return isinstance(exc, OSError) and exc.errno in FULL_ERRNOS


class SpoolWriteError(OSError):
    """A write on the spool volume failed; the message names the file and the free space left."""

    def __init__(self, path: Path, cause: OSError, free_bytes: int | None) -> None:
        free = "unknown" if free_bytes is None else f"{free_bytes / 1e6:.1f} MB"
        super().__init__(cause.errno, f"{cause.strerror or cause} (local spool file {path}; {free} free "
                                      "on the spool volume)", str(path))
        self.free_bytes = free_bytes


@dataclass(frozen=True)
class QueuedCapture:
    """One picture and its sidecar waiting in the spool."""

    capture_id: str
    image_path: Path
    sidecar_path: Path
    byte_size: int
    sha256: str
    captured_at_utc: datetime

    @property
    def file_name(self) -> str:
        """The picture's bare file name (also its name on the server)."""
        return self.image_path.name


@dataclass(frozen=True)
class SpoolUsage:
    """How full the spool is."""

    count: int
    queued_bytes: int
    free_bytes: int
    quota_bytes: int
    min_free_bytes: int

    @property
    def fraction(self) -> float:
        """Share of the quota in use."""
        return self.queued_bytes / self.quota_bytes


@dataclass(frozen=True)
class Admission:
    """Whether a scheduled capture may be taken, and whether room must be made first."""

    capture: bool
    reason: str
    evict_bytes: int = 0


def decide_admission(
    usage: SpoolUsage, cfg: SpoolSection, slot_utc: datetime, expected_bytes: int, evictable_bytes: int
) -> Admission:
    """Pure decision: capture normally, at a lowered rate, after evicting, or skip (table-tested).

    Full means the new picture would exceed the quota or push free disk below the floor. When high
    (above high_water_fraction of the quota) only slots at minute 0 of an hour divisible by
    reduced_rate_divisor, and reference hours, are kept; the rule depends only on the slot time, so
    both boxes keep the same instants.
    """
    over_quota = usage.queued_bytes + expected_bytes - cfg.quota_bytes
    under_floor = cfg.min_free_bytes - (usage.free_bytes - expected_bytes)
    need = max(over_quota, under_floor, 0)
    reference = slot_utc.hour in cfg.reference_hours_utc
    if need > 0:
        if cfg.eviction == "oldest_non_reference" and evictable_bytes >= need:
            return Admission(True, "evict_to_fit", evict_bytes=need)
        return Admission(False, "spool_full")
    if usage.fraction >= cfg.high_water_fraction and not reference:
        keep = slot_utc.minute == 0 and slot_utc.hour % cfg.reduced_rate_divisor == 0
        if not keep:
            return Admission(False, "spool_high_rate_lowered")
    return Admission(True, "ok")


class Spool:
    """Durable queue of captures on local disk."""

    def __init__(self, root: str | Path, cfg: SpoolSection, repair: bool = False) -> None:
        """Open the spool; `repair` (the daemon) moves pictures with a damaged sidecar to orphans/."""
        self.root = Path(root)
        self.cfg = cfg
        self.repair = repair
        self.queue_dir = self.root / "queue"
        self.state_dir = self.root / "state"
        self.orphan_dir = self.root / "orphans"
        self.outbox_dir = self.root / "outbox"
        self.reserve_path = self.root / RESERVE_NAME
        self._cache: dict[str, QueuedCapture] = {}  # sidecar name -> parsed capture (files never change)
        self.unreadable: dict[str, str] = {}  # sidecar name -> why it could not be read (logged once)
        self._unsaved: dict[str, dict[str, Any]] = {}  # bookkeeping kept in memory while it cannot be written
        for folder in (self.queue_dir, self.state_dir, self.orphan_dir, self.outbox_dir):
            with contextlib.suppress(PermissionError):  # an operator's read-only view of the daemon's spool
                folder.mkdir(parents=True, exist_ok=True)

    # ---- room for bookkeeping on a full volume -------------------------------------------------------

    def free_bytes(self) -> int | None:
        """Free bytes on the spool volume for this user, or None when it cannot be asked."""
        try:
            return shutil.disk_usage(self.root).free
        except OSError:
            return None

    def ensure_reserve(self) -> bool:
        """Set RESERVE_BYTES aside (a real allocation) when it is missing and the volume has room for it."""
        if self.reserve_path.exists():
            return True
        for stale in self.root.glob(f".{RESERVE_NAME}{TEMP_MARK}*"):  # a crash while it was being made
            with contextlib.suppress(FileNotFoundError):
                stale.unlink()
        free = self.free_bytes()
        if free is None or free < RESERVE_BYTES + self.cfg.min_free_bytes + RESERVE_BYTES:
            return False
        temp = self.root / f".{RESERVE_NAME}{TEMP_MARK}{os.getpid()}"
        try:
            fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                try:
                    os.posix_fallocate(fd, 0, RESERVE_BYTES)
                except OSError as exc:  # file systems without fallocate: write the blocks
                    if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL):
                        raise
                    os.write(fd, b"\0" * RESERVE_BYTES)
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(temp, self.reserve_path)
        except OSError as exc:
            with contextlib.suppress(FileNotFoundError):
                temp.unlink()
            log.warning("reserve_not_made", path=str(self.reserve_path), error=exc.strerror or str(exc))
            return False
        return True

    def release_reserve(self) -> bool:
        """Give the reserve back to the volume (the volume is full); False when there was none."""
        try:
            self.reserve_path.unlink()
        except FileNotFoundError:
            return False
        log.warning("reserve_released", path=str(self.reserve_path), free_bytes=self.free_bytes())
        return True

    def write_small(self, path: Path, text: str) -> None:
        """Atomically write a small file on the spool volume, using the reserve when the volume is full.

        Raises SpoolWriteError (an OSError naming the file and the free space) when it still cannot be written.
        """
        try:
            atomic_write_text(path, text)
            return
        except OSError as exc:
            first = exc
        if is_disk_full(first) and self.release_reserve():
            try:
                atomic_write_text(path, text)
                return
            except OSError as exc:
                first = exc
        raise SpoolWriteError(path, first, self.free_bytes()) from first

    # ---- writing ---------------------------------------------------------------------------------

    def temp_path(self, file_name: str) -> Path:
        """A hidden temp path in the queue folder (same file system as the final name)."""
        return self.queue_dir / f".{file_name}{TEMP_MARK}{os.getpid()}"

    def commit(self, temp_image: Path, sidecar: CaptureSidecar) -> QueuedCapture:
        """Make a picture durable under its final name, then its sidecar.

        The sidecar is first written and fsynced as a hidden `.NAME.json.pending` (so a full disk fails
        here, before anything has a final name); then picture and sidecar are renamed in that order and
        the folder fsynced. A crash between the renames is completed by recover().
        """
        final = self.queue_dir / sidecar.image.file_name
        side = self.queue_dir / sidecar_name(sidecar.image.file_name)
        pending = self.queue_dir / f".{side.name}{PENDING_SUFFIX}"
        try:
            with open(pending, "wb") as handle:
                handle.write(dump_sidecar(sidecar).encode("utf-8"))
                handle.flush()
                os.fsync(handle.fileno())
            fd = os.open(temp_image, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                pending.unlink()
            raise
        os.replace(temp_image, final)
        os.replace(pending, side)
        fsync_dir(self.queue_dir)
        log.info("stored", capture_id=sidecar.capture_id, bytes=sidecar.image.byte_size)
        return _queued(final, side, sidecar)

    def discard_temp(self, temp_image: Path) -> None:
        """Remove a temp file left by a failed capture."""
        with contextlib.suppress(FileNotFoundError):
            temp_image.unlink()

    # ---- reading ---------------------------------------------------------------------------------

    def captures(self) -> list[QueuedCapture]:
        """Every complete capture (picture and sidecar), oldest first."""
        out = []
        seen = set()
        for side in sorted(self.queue_dir.glob("*.json")):
            if side.name.startswith("."):
                continue
            image = side.with_name(side.name[: -len(".json")])
            if not image.exists():
                continue
            seen.add(side.name)
            cached = self._cache.get(side.name)
            if cached is None:
                if side.name in self.unreadable:
                    continue
                try:
                    sidecar = load_sidecar(side.read_bytes(), str(side))
                except OSError as exc:
                    self._unreadable(side, image, f"cannot read: {exc.strerror or exc}", damaged=False)
                    continue
                except FormatError as exc:  # a damaged sidecar must not stop (or flood) the queue
                    newer = exc.field == "format_version" and "newer" in str(exc)
                    self._unreadable(side, image, str(exc), damaged=not newer)
                    continue
                cached = self._cache[side.name] = _queued(image, side, sidecar)
            out.append(cached)
        for name in set(self._cache) - seen:
            del self._cache[name]
        return sorted(out, key=lambda q: q.capture_id)

    def _unreadable(self, side: Path, image: Path, why: str, damaged: bool) -> None:
        """Log a sidecar that cannot be used once; the daemon keeps a damaged one's picture in orphans/."""
        self.unreadable[side.name] = why
        if damaged and self.repair:
            try:
                os.replace(image, self.orphan_dir / image.name)
                os.replace(side, self.orphan_dir / f"{side.name}{DAMAGED_SUFFIX}")
                fsync_dir(self.queue_dir)
                fsync_dir(self.orphan_dir)
            except OSError as exc:
                log.error("bad_sidecar", path=str(side), error=why, not_moved=exc.strerror or str(exc))
                return
            log.error("bad_sidecar", path=str(side), error=why, picture_kept=str(self.orphan_dir / image.name))
            del self.unreadable[side.name]
            return
        log.error("bad_sidecar", path=str(side), error=why, picture=str(image))

    def usage(self) -> SpoolUsage:
        """Count, bytes and free disk right now (the reserve is not free: it is kept for bookkeeping)."""
        items = self.captures()
        free = shutil.disk_usage(self.root).free
        return SpoolUsage(
            count=len(items), queued_bytes=sum(q.byte_size for q in items), free_bytes=free,
            quota_bytes=self.cfg.quota_bytes, min_free_bytes=self.cfg.min_free_bytes,
        )

    def admit(self, slot_utc: datetime, expected_bytes: int) -> Admission:
        """Decide on one scheduled capture; evicts first when the policy allows and it is needed."""
        items = self.captures()
        evictable = [q for q in items if q.captured_at_utc.hour not in self.cfg.reference_hours_utc]
        decision = decide_admission(self.usage(), self.cfg, slot_utc, expected_bytes,
                                    sum(q.byte_size for q in evictable))
        if decision.evict_bytes:
            freed = 0
            for victim in evictable:
                if freed >= decision.evict_bytes:
                    break
                self.evict(victim)
                freed += victim.byte_size
        return decision

    # ---- removal ---------------------------------------------------------------------------------

    def remove(self, capture: QueuedCapture) -> None:
        """Delete a capture the server has receipted: picture first, then sidecar, then its state."""
        self._unsaved.pop(capture.capture_id, None)
        for path in (capture.image_path, capture.sidecar_path, self._state_path(capture.capture_id)):
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
        fsync_dir(self.queue_dir)
        fsync_dir(self.state_dir)

    def evict(self, capture: QueuedCapture) -> None:
        """Delete an un-uploaded capture under the eviction policy, recording it in evicted.jsonl."""
        line = json.dumps({"format_version": 1, "capture_id": capture.capture_id, "sha256": capture.sha256,
                           "byte_size": capture.byte_size,
                           "evicted_at_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")})
        try:
            _append_line(self.root / "evicted.jsonl", line)
        except OSError as exc:
            if not (is_disk_full(exc) and self.release_reserve()):
                raise SpoolWriteError(self.root / "evicted.jsonl", exc, self.free_bytes()) from exc
            _append_line(self.root / "evicted.jsonl", line)
        log.warning("evicted", capture_id=capture.capture_id, bytes=capture.byte_size)
        self.remove(capture)

    def evictions(self) -> list[dict[str, Any]]:
        """Every eviction recorded so far."""
        path = self.root / "evicted.jsonl"
        if not path.exists():
            return []
        out = []
        for line in path.read_text(encoding="utf-8").splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                out.append(json.loads(line))
        return out

    # ---- recovery --------------------------------------------------------------------------------

    def recover(self) -> dict[str, int]:
        """After a crash: drop temp files, finish interrupted commits, keep sidecar-less pictures in orphans/."""
        counts = {"temp_files": 0, "completed": 0, "orphans": 0, "lone_sidecars": 0}
        for path in list(self.queue_dir.iterdir()) + list(self.state_dir.iterdir()):
            if path.name.startswith(".") and TEMP_MARK in path.name:
                path.unlink()
                counts["temp_files"] += 1
        for path in sorted(self.queue_dir.iterdir()):
            name = path.name
            if name.startswith("."):
                if name.endswith(PENDING_SUFFIX):
                    side = self.queue_dir / name[1: -len(PENDING_SUFFIX)]
                    if side.with_name(side.name[:-5]).exists() and not side.exists():
                        os.replace(path, side)
                        counts["completed"] += 1
                    else:
                        path.unlink()
                        counts["temp_files"] += 1
                continue
            if path.suffix == ".json" and not path.with_name(name[:-5]).exists():
                path.unlink()  # the picture is removed first: this capture was already receipted
                counts["lone_sidecars"] += 1
        for path in sorted(self.queue_dir.iterdir()):
            if path.name.startswith(".") or path.suffix == ".json":
                continue
            if not path.with_name(sidecar_name(path.name)).exists():
                os.replace(path, self.orphan_dir / path.name)
                counts["orphans"] += 1
                log.warning("orphan_kept", file=path.name)
        fsync_dir(self.queue_dir)
        fsync_dir(self.orphan_dir)
        if any(counts.values()):
            log.info("recovered", **counts)
        return counts

    # ---- upload bookkeeping ----------------------------------------------------------------------

    def _state_path(self, capture_id: str) -> Path:
        return self.state_dir / f"{capture_id}.json"

    def state(self, capture_id: str) -> dict[str, Any]:
        """Upload bookkeeping of one capture (empty defaults when none)."""
        path = self._state_path(capture_id)
        blank: dict[str, Any] = {"format_version": STATE_FORMAT_VERSION, "attempts": 0, "sent_at_utc": None,
                                 "last_error": None, "quarantined": False, "reason": None,
                                 "resend_clean": False}
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            data = {}
        if isinstance(data, dict) and data.get("format_version", 0) <= STATE_FORMAT_VERSION:
            blank.update(data)
        blank.update(self._unsaved.get(capture_id, {}))
        return blank

    def set_state(self, capture_id: str, **changes: Any) -> dict[str, Any]:
        """Update one capture's upload bookkeeping, durably when the volume lets us.

        Bookkeeping never blocks an upload: when it cannot be written (full or read-only volume) it is kept in
        memory, logged once naming the file and the free space, and written with the next change that fits.
        Lost on a restart it only costs a re-send, which the server answers with `duplicate`.
        """
        data = self.state(capture_id)
        data.update(changes)
        path = self._state_path(capture_id)
        try:
            self.write_small(path, json.dumps(data, sort_keys=True) + "\n")
        except OSError as exc:
            if not self._unsaved:
                log.error("bookkeeping_not_saved", path=str(path), error=str(exc), kept="in memory")
            self._unsaved[capture_id] = data
            return data
        if self._unsaved.pop(capture_id, None) is not None and not self._unsaved:
            log.info("bookkeeping_saved_again", path=str(path))
        return data

    def clear_state(self, capture_id: str) -> None:
        """Forget attempts, sent time and quarantine (operator `queue retry`)."""
        self._unsaved.pop(capture_id, None)
        with contextlib.suppress(FileNotFoundError):
            self._state_path(capture_id).unlink()


def _append_line(path: Path, line: str) -> None:
    with open(path, "a", encoding="utf-8") as handle:
        handle.write(line + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def _queued(image: Path, side: Path, sidecar: CaptureSidecar) -> QueuedCapture:
    return QueuedCapture(
        capture_id=sidecar.capture_id, image_path=image, sidecar_path=side,
        byte_size=sidecar.image.byte_size, sha256=sidecar.image.sha256, captured_at_utc=sidecar.captured_at_utc,
    )
