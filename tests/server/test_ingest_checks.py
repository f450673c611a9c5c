"""Ingest checks added by the hardening campaign: cross-filesystem inboxes, plausible times, receipts that hash
the received bytes, and pictures that must decode cleanly."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from sqlalchemy import select

from server.alerts.rules import health_observations
from server.api.app import health_body
from server.context import ServerContext
from server.db.models import Capture, Station, Telemetry
from server.ingest.watcher import InboxWatcher
from shared.wire import make_capture_id
from tests.server.factory import HEIGHT, STATIONS, T0, WIDTH, make_jpeg, make_server, sidecar_doc, upload
from tests.server.test_ingest import _telemetry_doc

LEFT, RIGHT = STATIONS["left"], STATIONS["right"]
NOW = datetime(2026, 5, 2, 12, 0, 0, tzinfo=UTC)


def _sqlite(tmp_path: Path, **sections: Any) -> ServerContext:
    return make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}", **sections)


def _receipt(ctx: ServerContext, station: str, capture_id: str) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads((ctx.paths.station_inbox(station) / "receipts" / f"{capture_id}.json")
                                     .read_text())
    return doc


def _codes(report: Any) -> list[str]:
    return sorted(q["code"] for q in report.quarantined)


# -- cross-filesystem inbox (EXDEV) ---------------------------------------------------------------------------

@pytest.fixture
def other_fs_dir(tmp_path: Path) -> Iterator[Path]:
    """A folder on another filesystem than tmp_path (/dev/shm is a tmpfs here)."""
    shm = Path("/dev/shm")
    if not shm.is_dir() or os.stat(shm).st_dev == os.stat(tmp_path).st_dev:
        pytest.skip("no second filesystem (/dev/shm) here; tests/shared/test_fsutil.py injects EXDEV instead")
    folder = shm / f"slopewatch-test-{uuid.uuid4().hex[:10]}"
    folder.mkdir()
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def test_inbox_on_another_filesystem_quarantines_and_keeps_telemetry(tmp_path: Path, other_fs_dir: Path) -> None:
    ctx = _sqlite(tmp_path, ingest={"inbox_dir": str(other_fs_dir)})
    assert os.stat(ctx.paths.inbox).st_dev != os.stat(ctx.paths.data_dir).st_dev
    bad = upload(ctx, LEFT, T0, 1)
    bad.image.write_bytes(bad.image.read_bytes()[:-10] + b"\xff\xd9")  # size mismatch: quarantined
    claimed = bad.image.read_bytes()
    good = upload(ctx, RIGHT, T0, 2)
    folder = ctx.paths.station_inbox(LEFT) / "telemetry"
    folder.mkdir()
    doc = folder / f"telemetry-{LEFT}-20260501T121500Z.json"
    doc.write_text(json.dumps(_telemetry_doc(LEFT, "2026-05-01T12:15:00Z", 12.1)))
    for _ in range(2):  # the second pass finds nothing left to do and leaves no empty folders
        report = InboxWatcher(ctx).run_once()
    assert report.problems == []
    quarantined = [d for d in ctx.paths.quarantine.rglob("*") if d.is_dir() and (d / "reason.json").exists()]
    assert len(quarantined) == 1
    assert sorted(p.name for p in quarantined[0].iterdir()) == ["00-" + bad.image.name, "01-" + bad.sidecar.name,
                                                                "reason.json"]
    assert (quarantined[0] / ("00-" + bad.image.name)).read_bytes() == claimed
    empty = [d for d in ctx.paths.quarantine.rglob("*") if d.is_dir() and not any(d.iterdir())]
    assert empty == []
    assert (ctx.paths.data_dir / "telemetry" / LEFT / doc.name).is_file() and not doc.exists()
    assert not good.image.exists()
    with ctx.sessions() as s:
        assert s.scalar(select(Capture.capture_id)) == good.capture_id
    ctx.close()


# -- implausible times ------------------------------------------------------------------------------------------

def test_a_picture_from_the_future_is_quarantined_and_never_moves_latest(tmp_path: Path) -> None:
    ctx = _sqlite(tmp_path)
    ok = upload(ctx, LEFT, T0, 1)
    InboxWatcher(ctx).run_once(NOW)
    future = upload(ctx, LEFT, datetime(2099, 1, 1, tzinfo=UTC), 2)
    report = InboxWatcher(ctx).run_once(NOW)
    assert _codes(report) == ["time_in_future"] and report.stored == []
    assert "2099-01-01T00:00:00" in report.quarantined[0]["reason"]
    assert _receipt(ctx, LEFT, future.capture_id)["status"] == "quarantined"
    with ctx.sessions() as s:
        station = s.get(Station, LEFT)
        assert station is not None and station.last_capture_at == T0
        assert s.scalar(select(Capture.capture_id)) == ok.capture_id
        later = NOW + timedelta(hours=12)
        rules = {(o.rule, o.subject): o for o in health_observations(s, ctx.config.alerts, ctx.site, later)}
    assert rules[("no_pictures", LEFT)].level == "attention"
    assert json.loads(health_body(ctx))["last_capture_at"].startswith("2026-05-01T12:00:00")
    ctx.close()


def test_clock_tolerance_bounds_the_future(tmp_path: Path) -> None:
    ctx = _sqlite(tmp_path, ingest={"clock_tolerance_s": 30.0})
    near = upload(ctx, LEFT, NOW + timedelta(seconds=20), 1)
    far = upload(ctx, RIGHT, NOW + timedelta(seconds=40), 2)
    report = InboxWatcher(ctx).run_once(NOW)
    assert report.stored == [near.capture_id] and _codes(report) == ["time_in_future"]
    assert not far.image.exists() and "clock tolerance of 30 s" in report.quarantined[0]["reason"]
    ctx.close()


def test_telemetry_from_the_future_or_before_installation_is_quarantined(tmp_path: Path) -> None:
    ctx = _sqlite(tmp_path)
    ctx.site.installed_utc = datetime(2026, 4, 1, tzinfo=UTC)
    folder = ctx.paths.station_inbox(LEFT) / "telemetry"
    folder.mkdir()
    for stamp, when in [("21990101T000000Z", "2199-01-01T00:00:00Z"), ("20260301T000000Z", "2026-03-01T00:00:00Z"),
                        ("20260501T121500Z", "2026-05-01T12:15:00Z")]:
        (folder / f"telemetry-{LEFT}-{stamp}.json").write_text(json.dumps(_telemetry_doc(LEFT, when, 12.0)))
    old = upload(ctx, RIGHT, datetime(2026, 3, 31, 23, 0, tzinfo=UTC), 3)
    report = InboxWatcher(ctx).run_once(NOW)
    assert report.telemetry == 1
    assert _codes(report) == ["before_installation", "before_installation", "time_in_future"]
    assert any("installed_utc 2026-04-01T00:00:00" in q["reason"] for q in report.quarantined)
    assert not old.image.exists()
    with ctx.sessions() as s:
        station = s.get(Station, LEFT)
        assert station is not None and station.last_telemetry_at == datetime(2026, 5, 1, 12, 15, tzinfo=UTC)
        assert [t.t_utc.year for t in s.scalars(select(Telemetry)).all()] == [2026]
    ctx.close()


def test_site_installed_utc_needs_a_zone() -> None:
    import tomllib

    from shared.config import parse_config
    from shared.config.loader import ConfigError
    from shared.config.site import SiteConfig
    from tests.server.factory import site_text

    doc = tomllib.loads(site_text())
    doc["installed_utc"] = datetime(2026, 4, 1)
    with pytest.raises(ConfigError, match="installed_utc"):
        parse_config(doc, SiteConfig, "site.toml")
    doc["installed_utc"] = datetime(2026, 4, 1, tzinfo=UTC)
    assert parse_config(doc, SiteConfig, "site.toml").installed_utc == datetime(2026, 4, 1, tzinfo=UTC)


# -- receipts hash what arrived --------------------------------------------------------------------------------

@pytest.mark.parametrize("damage", ["truncated", "padded", "not_a_jpeg"])
def test_receipt_of_a_refused_picture_carries_the_received_hash(tmp_path: Path, damage: str) -> None:
    ctx = _sqlite(tmp_path)
    up = upload(ctx, LEFT, T0, 1)
    data = up.image.read_bytes()
    arrived = {"truncated": data[: len(data) // 2], "padded": data + b"\0" * 100,
               "not_a_jpeg": b"x" * len(data)}[damage]
    up.image.write_bytes(arrived)
    report = InboxWatcher(ctx).run_once()
    assert len(report.quarantined) == 1
    receipt = _receipt(ctx, LEFT, up.capture_id)
    assert receipt["status"] == "quarantined"
    assert receipt["sha256"] == hashlib.sha256(arrived).hexdigest() != up.sha256
    ctx.close()


# -- pictures decode cleanly ------------------------------------------------------------------------------------

def _scan_cut(data: bytes) -> bytes:
    """Entropy-coded data cut short but the file still ends with EOI (lenient decoders paint it grey)."""
    sos = data.index(b"\xff\xda")
    return data[: sos + (len(data) - sos) // 2] + b"\xff\xd9"


def test_corrupt_jpeg_entropy_data_is_quarantined(tmp_path: Path) -> None:
    ctx = _sqlite(tmp_path)
    corrupt = _scan_cut(make_jpeg(seed=3))
    assert cv2.imdecode(np.frombuffer(corrupt, np.uint8), cv2.IMREAD_GRAYSCALE) is not None  # OpenCV says ok
    bad = upload(ctx, LEFT, T0, 1, data=corrupt)
    good = upload(ctx, RIGHT, T0, 2)
    report = InboxWatcher(ctx).run_once()
    assert report.stored == [good.capture_id] and _codes(report) == ["corrupt_image"]
    assert "JPEG" in report.quarantined[0]["reason"]
    receipt = _receipt(ctx, LEFT, bad.capture_id)
    assert receipt["status"] == "quarantined" and receipt["sha256"] == bad.sha256
    ctx.close()


def test_corrupt_png_is_quarantined(tmp_path: Path) -> None:
    ctx = _sqlite(tmp_path)
    ok, encoded = cv2.imencode(".png", np.full((HEIGHT, WIDTH), 128, np.uint8))
    assert ok
    png = bytearray(encoded.tobytes())
    idat = png.index(b"IDAT")
    png[idat + 6] ^= 0xFF  # inside the zlib stream: its chunk CRC no longer matches
    data = bytes(png)
    name = f"{make_capture_id(LEFT, 'cam', T0, 1)}.png"
    doc = sidecar_doc(LEFT, T0, 1, data, name)
    doc["image"]["media_type"] = "image/png"
    upload(ctx, LEFT, T0, 1, data=data, name=name, doc=doc)
    report = InboxWatcher(ctx).run_once()
    assert _codes(report) == ["corrupt_image"] and "PNG" in report.quarantined[0]["reason"]
    ctx.close()


def test_verify_rejects_an_archived_picture_with_corrupt_scan_data(tmp_path: Path) -> None:
    """A picture archived before ingest decoded strictly (or damaged in the archive) is rejected by verify."""
    from server.db.models import Epoch
    from server.pairing import pair_pending
    from server.processing.worker import process_available
    from tests.server.factory import upload_pair

    ctx = _sqlite(tmp_path)
    upload_pair(ctx, T0, 0)
    InboxWatcher(ctx).run_once()
    with ctx.sessions() as s:
        cap = s.scalars(select(Capture).where(Capture.station_id == LEFT)).one()
        archived = ctx.paths.resolve(cap.archive_path)
    archived.write_bytes(_scan_cut(archived.read_bytes()))
    assert cv2.imdecode(np.frombuffer(archived.read_bytes(), np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8) is not None
    pair_pending(ctx, T0 + timedelta(minutes=30))
    assert process_available(ctx) == ["rejected"]
    with ctx.sessions() as s:
        epoch = s.scalars(select(Epoch)).one()
        assert cap.capture_id in (epoch.reason or "") and "does not decode cleanly" in (epoch.reason or "")
    ctx.close()


def test_a_picture_rewritten_after_its_check_is_not_archived(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The station owns its inbox files and may write to one after its sidecar arrived: the archive copy is
    hashed as it is written, so other bytes never sit in the archive under the checked hash."""
    ctx = _sqlite(tmp_path)
    up = upload(ctx, LEFT, T0, 1)
    real = InboxWatcher._check

    def check_then_rewrite(self: InboxWatcher, *args: Any) -> Any:
        out = real(self, *args)
        up.image.write_bytes(make_jpeg(seed=77))
        return out

    monkeypatch.setattr(InboxWatcher, "_check", check_then_rewrite)
    report = InboxWatcher(ctx).run_once()
    assert report.stored == [] and _codes(report) == ["changed_during_ingest"]
    assert list((ctx.paths.archive).rglob("*.jpg")) == []
    receipt = _receipt(ctx, LEFT, up.capture_id)
    assert receipt["status"] == "quarantined"
    assert receipt["sha256"] == hashlib.sha256(make_jpeg(seed=77)).hexdigest()  # what is there now
    ctx.close()
