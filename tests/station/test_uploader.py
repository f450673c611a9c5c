"""Uploader semantics on the folder transport: resume, damaged .part, receipts, windows, bandwidth cap."""

from __future__ import annotations

import json
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import pytest

from shared.config.station import SpoolSection, UploadSection
from shared.errors import FormatError
from shared.fsutil import sha256_file
from shared.wire import Receipt, dump_receipt, parse_receipt
from station.sim.receipt_writer import process_inbox
from station.spool import Spool
from station.transport_folder import FolderTransport
from station.uploader import RateLimiter, Uploader, in_window, send_file
from tests.station.helpers import store_fake_capture

T_RECEIVED = "2026-05-01T08:00:00Z"


def test_resume_from_a_matching_prefix_sends_only_the_rest(tmp_path: Path) -> None:
    local = tmp_path / "a.bin"
    local.write_bytes(bytes(range(256)) * 4000)
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    (inbox / "a.bin.part").write_bytes(local.read_bytes()[:300_000])
    sent = send_file(FolderTransport(inbox), local, "a.bin", RateLimiter(None), threading.Event())
    assert sent == local.stat().st_size - 300_000
    assert (inbox / "a.bin").read_bytes() == local.read_bytes()
    assert not (inbox / "a.bin.part").exists()


def test_damaged_tail_is_cut_back_to_what_matches(tmp_path: Path) -> None:
    data = bytes(range(256)) * 4000
    local = tmp_path / "a.bin"
    local.write_bytes(data)
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    (inbox / "a.bin.part").write_bytes(data[:500_000] + b"x" * 30_000)
    sent = send_file(FolderTransport(inbox), local, "a.bin", RateLimiter(None), threading.Event())
    assert (inbox / "a.bin").read_bytes() == data
    assert sent == len(data) - (530_000 - 65536)  # cut back one 64 KiB window below the damage


def test_damage_inside_the_file_is_caught_by_the_receipt_and_sent_clean(tmp_path: Path) -> None:
    spool = Spool(tmp_path / "spool", SpoolSection())
    capture = store_fake_capture(spool, size=300_000)
    inbox, archive = tmp_path / "inbox", tmp_path / "archive"
    inbox.mkdir()
    uploader = Uploader(spool, lambda: FolderTransport(inbox), UploadSection(receipt_wait_s=1e-6))
    uploader.run_round()
    image = inbox / capture.file_name
    damaged = bytearray(image.read_bytes())
    damaged[1000:1010] = b"0123456789"
    image.write_bytes(bytes(damaged))
    assert process_inbox(inbox, archive)[0].status == "quarantined"
    uploader.run_round()  # sees the mismatching receipt, clears the server side, sends from zero
    receipts = process_inbox(inbox, archive)
    assert [r.status for r in receipts] == ["stored"]
    assert uploader.run_round().confirmed == [capture.capture_id]
    assert sha256_file(archive / capture.file_name) == capture.sha256


def test_receipt_with_the_same_sha_deletes_and_a_different_one_does_not(tmp_path: Path) -> None:
    spool = Spool(tmp_path / "spool", SpoolSection())
    good = store_fake_capture(spool, index=0)
    other = store_fake_capture(spool, index=1)
    inbox = tmp_path / "inbox"
    (inbox / "receipts").mkdir(parents=True)
    (inbox / "receipts" / f"{good.capture_id}.json").write_bytes(
        dump_receipt(Receipt(capture_id=good.capture_id, sha256=good.sha256, received_at_utc=T_RECEIVED,
                             status="stored")))
    (inbox / "receipts" / f"{other.capture_id}.json").write_bytes(
        dump_receipt(Receipt(capture_id=other.capture_id, sha256="0" * 64, received_at_utc=T_RECEIVED,
                             status="stored")))
    uploader = Uploader(spool, lambda: FolderTransport(inbox), UploadSection())
    result = uploader.run_round()
    assert result.confirmed == [good.capture_id]
    assert [q.capture_id for q in spool.captures()] == [other.capture_id]
    assert result.uploaded == [other.capture_id]  # sent again: the server holds other bytes


def test_quarantine_receipt_keeps_the_local_copy(tmp_path: Path) -> None:
    spool = Spool(tmp_path / "spool", SpoolSection())
    capture = store_fake_capture(spool)
    inbox = tmp_path / "inbox"
    (inbox / "receipts").mkdir(parents=True)
    (inbox / "receipts" / f"{capture.capture_id}.json").write_bytes(
        dump_receipt(Receipt(capture_id=capture.capture_id, sha256=capture.sha256, received_at_utc=T_RECEIVED,
                             status="quarantined", reason="unknown station")))
    result = Uploader(spool, lambda: FolderTransport(inbox), UploadSection()).run_round()
    assert result.quarantined == [capture.capture_id]
    assert spool.state(capture.capture_id)["quarantined"] is True
    assert len(spool.captures()) == 1


def test_full_cycle_with_the_receipt_writer_and_no_duplicates(tmp_path: Path) -> None:
    spool = Spool(tmp_path / "spool", SpoolSection())
    captures = [store_fake_capture(spool, index=i) for i in range(5)]
    inbox, archive = tmp_path / "inbox", tmp_path / "archive"
    inbox.mkdir()
    uploader = Uploader(spool, lambda: FolderTransport(inbox), UploadSection())
    assert len(uploader.run_round().uploaded) == 5
    assert uploader.run_round().uploaded == []  # waiting for receipts, nothing re-sent
    receipts = process_inbox(inbox, archive)
    assert {r.status for r in receipts} == {"stored"}
    assert len(uploader.run_round().confirmed) == 5
    assert spool.captures() == []
    for capture in captures:
        assert sha256_file(archive / capture.file_name) == capture.sha256


def test_telemetry_outbox_is_uploaded_then_removed(tmp_path: Path) -> None:
    spool = Spool(tmp_path / "spool", SpoolSection())
    (spool.outbox_dir / "telemetry-left-1.json").write_text(json.dumps({"kind": "telemetry"}))
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    assert Uploader(spool, lambda: FolderTransport(inbox), UploadSection()).run_round().telemetry_sent == 1
    assert (inbox / "telemetry" / "telemetry-left-1.json").exists()
    assert list(spool.outbox_dir.iterdir()) == []


@pytest.mark.parametrize(("hour", "minute", "windows", "open_"), [
    (10, 0, [], True), (10, 0, ["09:00-11:00"], True), (11, 0, ["09:00-11:00"], False),
    (23, 30, ["22:00-02:00"], True), (3, 0, ["22:00-02:00"], False), (8, 59, ["09:00-11:00", "06:00-07:00"], False),
])
def test_upload_windows(hour: int, minute: int, windows: list[str], open_: bool) -> None:
    assert in_window(datetime(2026, 5, 1, hour, minute, tzinfo=UTC), windows) is open_


def test_bandwidth_cap_paces_the_bytes() -> None:
    limiter = RateLimiter(200_000)
    start = time.monotonic()
    for _ in range(20):
        limiter.consume(20_000)
    # 400 kB at 200 kB/s with a 200 kB initial bucket: at least ~1 s
    assert time.monotonic() - start >= 0.9
    assert limiter.total == 400_000


def test_bad_windows_and_receipts_are_refused() -> None:
    with pytest.raises(ValueError, match="HH:MM"):
        UploadSection(windows_utc=["9-11"])
    with pytest.raises(FormatError, match="sha256"):
        parse_receipt(b'{"format_version":1,"capture_id":"20260501T080000000Z-left-cam-0001","sha256":"abc",'
                      b'"received_at_utc":"2026-05-01T08:00:00Z","status":"stored"}')
    with pytest.raises(FormatError, match="duplicate key"):
        parse_receipt(b'{"format_version":1,"format_version":1}')
    with pytest.raises(FormatError, match="newer"):
        parse_receipt(b'{"format_version":2}')
