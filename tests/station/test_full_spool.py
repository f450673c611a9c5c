"""A full spool volume (a real tmpfs filled to the last byte): uploads still drain it, messages name path and space."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import pytest

from shared.config.station import SpoolSection, UploadSection
from station.sim.receipt_writer import process_inbox
from station.spool import Spool, SpoolWriteError
from station.transport_folder import FolderTransport
from station.uploader import Uploader
from tests.station.helpers import fill_volume, store_fake_capture

MB = 1_000_000


def uploader_for(spool: Spool, inbox: Path) -> Uploader:
    inbox.mkdir(exist_ok=True)
    return Uploader(spool, lambda: FolderTransport(inbox), UploadSection(receipt_wait_s=3600))


def test_full_spool_uploads_and_drains_with_the_reserve(tmp_path: Path, small_volume: Callable[[int], Path]) -> None:
    volume = small_volume(4 * MB)
    spool = Spool(volume, SpoolSection(min_free_bytes=0))
    assert spool.ensure_reserve()
    stored = [store_fake_capture(spool, size=600_000, index=i) for i in range(3)]
    filler = fill_volume(volume)
    with pytest.raises(OSError):
        (volume / "probe").write_bytes(b"x" * 8192)  # the volume really is full
    up = uploader_for(spool, tmp_path / "inbox")
    first = up.run_round()
    assert first.error is None and first.uploaded == [q.capture_id for q in stored]
    process_inbox(tmp_path / "inbox", tmp_path / "archive")
    second = up.run_round()
    assert second.confirmed == [q.capture_id for q in stored] and spool.captures() == []
    assert sorted(p.name for p in (tmp_path / "archive").iterdir() if p.suffix == ".jpg") == \
        sorted(q.file_name for q in stored)
    filler.unlink()
    up.run_round()
    assert spool.reserve_path.exists()  # set aside again once there is room


def test_full_spool_without_reserve_keeps_bookkeeping_in_memory_and_names_the_file(
        tmp_path: Path, small_volume: Callable[[int], Path], caplog: pytest.LogCaptureFixture) -> None:
    volume = small_volume(2 * MB)
    spool = Spool(volume, SpoolSection(min_free_bytes=0))
    stored = store_fake_capture(spool, size=500_000)
    fill_volume(volume)
    with pytest.raises(SpoolWriteError) as info:
        spool.write_small(spool.state_dir / "x.json", "{}" * 10_000)
    assert str(spool.state_dir / "x.json") in str(info.value) and "MB free on the spool volume" in str(info.value)
    up = uploader_for(spool, tmp_path / "inbox")
    with caplog.at_level(logging.INFO):
        result = up.run_round()
    assert result.error is None and result.uploaded == [stored.capture_id]
    lines = [str(getattr(r, "fields", {})) for r in caplog.records if r.getMessage() == "bookkeeping_not_saved"]
    assert len(lines) == 1 and str(spool.state_dir) in lines[0] and "MB free" in lines[0]
    assert spool.state(stored.capture_id)["sent_at_utc"] is not None  # remembered in memory
    process_inbox(tmp_path / "inbox", tmp_path / "archive")
    assert up.run_round().confirmed == [stored.capture_id]


def test_a_full_inbox_is_named_as_the_servers_side(tmp_path: Path, small_volume: Callable[[int], Path]) -> None:
    inbox = small_volume(500_000)
    spool = Spool(tmp_path / "spool", SpoolSection(min_free_bytes=0))
    stored = store_fake_capture(spool, size=800_000)
    result = uploader_for(spool, inbox).run_round()
    assert result.error is not None and f"inbox file {inbox}" in result.error and "No space" in result.error
    assert [q.capture_id for q in spool.captures()] == [stored.capture_id]  # kept for the next round
