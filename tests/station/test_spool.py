"""The spool: durable commit order, crash recovery, quota/floor admission, eviction policy, ENOSPC."""

from __future__ import annotations

import errno
import os
from datetime import UTC, datetime
from pathlib import Path

import pytest

from shared.config.station import SpoolSection
from station.spool import Spool, SpoolUsage, decide_admission
from tests.station.helpers import BASE, store_fake_capture

GB = 1024**3


def usage(queued: int, free: int, quota: int = 10_000, floor: int = 1_000) -> SpoolUsage:
    return SpoolUsage(count=1, queued_bytes=queued, free_bytes=free, quota_bytes=quota, min_free_bytes=floor)


@pytest.mark.parametrize(
    ("queued", "free", "slot", "eviction", "evictable", "expected"),
    [
        (0, 10**9, (8, 0), "never", 0, ("ok", True)),
        (8_500, 10**9, (9, 0), "never", 0, ("spool_high_rate_lowered", False)),   # high: 9h not kept
        (8_500, 10**9, (8, 0), "never", 0, ("ok", True)),                         # high: 8 % 4 == 0
        (8_500, 10**9, (12, 30), "never", 0, ("ok", True)),                       # reference hour kept
        (8_500, 10**9, (8, 30), "never", 0, ("spool_high_rate_lowered", False)),  # minute 30 dropped
        (9_900, 10**9, (12, 0), "never", 5_000, ("spool_full", False)),           # never evicts
        (9_900, 10**9, (12, 0), "oldest_non_reference", 5_000, ("evict_to_fit", True)),
        (9_900, 10**9, (12, 0), "oldest_non_reference", 100, ("spool_full", False)),  # not enough to evict
        (0, 1_200, (8, 0), "never", 0, ("spool_full", False)),                    # free-disk floor
    ],
)
def test_admission_table(queued: int, free: int, slot: tuple[int, int], eviction: str, evictable: int,
                         expected: tuple[str, bool]) -> None:
    cfg = SpoolSection(quota_bytes=10_000, min_free_bytes=1_000, eviction=eviction,  # type: ignore[arg-type]
                       reference_hours_utc=[12], reduced_rate_divisor=4, high_water_fraction=0.8)
    got = decide_admission(usage(queued, free), cfg, datetime(2026, 5, 1, *slot, tzinfo=UTC), 500, evictable)
    assert (got.reason, got.capture) == expected


def test_commit_lists_and_survives_reopen(tmp_path: Path) -> None:
    spool = Spool(tmp_path, SpoolSection())
    first = store_fake_capture(spool, index=0)
    second = store_fake_capture(spool, index=1)
    again = Spool(tmp_path, SpoolSection())
    assert [q.capture_id for q in again.captures()] == [first.capture_id, second.capture_id]
    assert again.usage().queued_bytes == first.byte_size + second.byte_size
    assert not [p for p in (tmp_path / "queue").iterdir() if p.name.startswith(".")]


def test_recover_finishes_interrupted_commit_and_keeps_orphans(tmp_path: Path) -> None:
    spool = Spool(tmp_path, SpoolSection())
    done = store_fake_capture(spool, index=0)
    # crash after the picture's rename but before the sidecar's: the .pending sidecar is completed
    side_text = done.sidecar_path.read_bytes()
    done.sidecar_path.unlink()
    (spool.queue_dir / f".{done.sidecar_path.name}.pending").write_bytes(side_text)
    # crash during the shot: a temp file
    (spool.queue_dir / ".x.img.tmp-123").write_bytes(b"half")
    # a picture with no sidecar at all
    (spool.queue_dir / "20260501T090000000Z-left-cam-0009.jpg").write_bytes(b"lonely")
    # a sidecar whose picture was removed after a receipt
    (spool.queue_dir / "gone.jpg.json").write_text("{}")
    counts = Spool(tmp_path, SpoolSection()).recover()
    assert counts == {"temp_files": 1, "completed": 1, "orphans": 1, "lone_sidecars": 1}
    assert [q.capture_id for q in spool.captures()] == [done.capture_id]
    assert (spool.orphan_dir / "20260501T090000000Z-left-cam-0009.jpg").read_bytes() == b"lonely"


def test_eviction_keeps_reference_hours_and_records_it(tmp_path: Path) -> None:
    cfg = SpoolSection(quota_bytes=10_000, min_free_bytes=0, eviction="oldest_non_reference",
                       reference_hours_utc=[8])
    spool = Spool(tmp_path, cfg)
    ref = store_fake_capture(spool, size=4000, index=0, when=BASE)                   # 08:00, reference
    old = store_fake_capture(spool, size=4000, index=1, when=BASE.replace(hour=9))   # evictable
    decision = spool.admit(BASE.replace(hour=10), 3000)
    assert decision.capture and decision.reason == "evict_to_fit"
    assert [q.capture_id for q in spool.captures()] == [ref.capture_id]
    assert [e["capture_id"] for e in spool.evictions()] == [old.capture_id]


def test_never_policy_refuses_instead_of_deleting(tmp_path: Path) -> None:
    spool = Spool(tmp_path, SpoolSection(quota_bytes=9_000, min_free_bytes=0))
    store_fake_capture(spool, size=4000, index=0)
    store_fake_capture(spool, size=4000, index=1)
    decision = spool.admit(BASE.replace(hour=10), 3000)
    assert (decision.capture, decision.reason) == (False, "spool_full")
    assert len(spool.captures()) == 2 and spool.evictions() == []


def test_enospc_during_commit_leaves_nothing_under_a_final_name(tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    spool = Spool(tmp_path, SpoolSection())
    real_fsync = os.fsync

    def full_disk(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full_disk)
    with pytest.raises(OSError, match="No space"):
        store_fake_capture(spool, index=0)
    monkeypatch.setattr(os, "fsync", real_fsync)
    visible = [p.name for p in spool.queue_dir.iterdir() if not p.name.startswith(".")]
    assert visible == []
    assert spool.captures() == []


def test_state_is_durable_and_cleared(tmp_path: Path) -> None:
    spool = Spool(tmp_path, SpoolSection())
    capture = store_fake_capture(spool)
    spool.set_state(capture.capture_id, attempts=3, quarantined=True)
    assert Spool(tmp_path, SpoolSection()).state(capture.capture_id)["attempts"] == 3
    spool.clear_state(capture.capture_id)
    assert spool.state(capture.capture_id)["quarantined"] is False


def test_damaged_sidecar_keeps_the_picture_and_logs_once(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    spool = Spool(tmp_path, SpoolSection())
    good = store_fake_capture(spool, index=0)
    hurt = store_fake_capture(spool, index=1)
    hurt.sidecar_path.write_text('{"format_version": 1, "station_id": ')  # torn by a bad card
    reader = Spool(tmp_path, SpoolSection())  # an operator command: reports, moves nothing
    for _ in range(5):
        assert [q.capture_id for q in reader.captures()] == [good.capture_id]
    assert [r.getMessage() for r in caplog.records].count("bad_sidecar") == 1
    assert hurt.image_path.exists()
    daemon = Spool(tmp_path, SpoolSection(), repair=True)
    assert [q.capture_id for q in daemon.captures()] == [good.capture_id]
    kept = spool.orphan_dir / hurt.file_name
    assert kept.read_bytes() and (spool.orphan_dir / f"{hurt.sidecar_path.name}.damaged").exists()
    assert not hurt.image_path.exists()
