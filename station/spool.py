"""The local picture store: durable captures, quota and free-disk floor, rate lowering, documented eviction.

Layout under spool_dir (see deploy/station/README.md):
  queue/<capture_id>.<ext>        the picture (written first: temp -> fsync -> rename -> fsync folder)
  queue/<capture_id>.<ext>.json   its CaptureSidecar (written last; a picture counts only with its sidecar)
  state/<capture_id>.json         upload bookkeeping (attempts, sent time, quarantine)
  orphans/                        pictures found without a sidecar after a crash (kept, reported)
  outbox/                         telemetry documents waiting for upload
  evicted.jsonl                   one line per evicted picture (only with eviction = "oldest_non_reference")
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from shared.config.station import SpoolSection
from shared.fsutil import atomic_write_text, fsync_dir
from shared.log import get_logger
from shared.wire import CaptureSidecar, dump_sidecar, load_sidecar, sidecar_name

log = get_logger("station.spool")

STATE_FORMAT_VERSION = 1
TEMP_MARK = ".tmp-"
PENDING_SUFFIX = ".pending"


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

    def __init__(self, root: str | Path, cfg: SpoolSection) -> None:
        self.root = Path(root)
        self.cfg = cfg
        self.queue_dir = self.root / "queue"
        self.state_dir = self.root / "state"
        self.orphan_dir = self.root / "orphans"
        self.outbox_dir = self.root / "outbox"
        self._cache: dict[str, QueuedCapture] = {}  # sidecar name -> parsed capture (files never change)
        for folder in (self.queue_dir, self.state_dir, self.orphan_dir, self.outbox_dir):
            folder.mkdir(parents=True, exist_ok=True)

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
                try:
                    sidecar = load_sidecar(side.read_bytes(), str(side))
                except Exception as exc:  # a damaged sidecar must not stop the queue
                    log.error("bad_sidecar", path=str(side), error=str(exc))
                    continue
                cached = self._cache[side.name] = _queued(image, side, sidecar)
            out.append(cached)
        for name in set(self._cache) - seen:
            del self._cache[name]
        return sorted(out, key=lambda q: q.capture_id)

    def usage(self) -> SpoolUsage:
        """Count, bytes and free disk right now."""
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
        with open(self.root / "evicted.jsonl", "a", encoding="utf-8") as handle:
            handle.write(line + "\n")
            handle.flush()
            os.fsync(handle.fileno())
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
        except (FileNotFoundError, json.JSONDecodeError):
            return blank
        if not isinstance(data, dict) or data.get("format_version", 0) > STATE_FORMAT_VERSION:
            return blank
        blank.update(data)
        return blank

    def set_state(self, capture_id: str, **changes: Any) -> dict[str, Any]:
        """Update and durably write one capture's upload bookkeeping."""
        data = self.state(capture_id)
        data.update(changes)
        atomic_write_text(self._state_path(capture_id), json.dumps(data, sort_keys=True) + "\n")
        return data

    def clear_state(self, capture_id: str) -> None:
        """Forget attempts, sent time and quarantine (operator `queue retry`)."""
        with contextlib.suppress(FileNotFoundError):
            self._state_path(capture_id).unlink()


def _queued(image: Path, side: Path, sidecar: CaptureSidecar) -> QueuedCapture:
    return QueuedCapture(
        capture_id=sidecar.capture_id, image_path=image, sidecar_path=side,
        byte_size=sidecar.image.byte_size, sha256=sidecar.image.sha256, captured_at_utc=sidecar.captured_at_utc,
    )
