"""Ingest takes each input on its own: a poison file is quarantined (or, when the server is at fault, left and
reported once), and the rest of that station, the other stations, pairing, alerts and mail go on."""

from __future__ import annotations

import json
import os
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select
from sqlalchemy.exc import OperationalError

from server.api.app import health_body
from server.context import ServerContext
from server.db.models import Capture, Quarantined, Telemetry
from server.ingest import watcher as watcher_module
from server.ingest.status import read_status
from server.ingest.watcher import InboxWatcher
from server.service import tick
from shared.cli import main
from tests.server.factory import STATIONS, T0, make_server, upload, upload_pair
from tests.server.test_ingest import _telemetry_doc

LEFT, RIGHT = STATIONS["left"], STATIONS["right"]


def _sqlite(tmp_path: Path, **sections: Any) -> ServerContext:
    return make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}", **sections)


def _count(ctx: ServerContext, model: Any) -> int:
    with ctx.sessions() as s:
        return int(s.scalar(select(func.count()).select_from(model)) or 0)


def _telemetry(station: str, stamp: str, **sensors: Any) -> dict[str, Any]:
    doc = _telemetry_doc(station, stamp, 12.4)
    doc["sensors"].update(sensors)
    return doc


def test_receipts_replaced_by_a_file_is_quarantined_and_the_station_goes_on(tmp_path: Path, db_url: str) -> None:
    ctx = make_server(tmp_path, db_url)
    receipts = ctx.paths.station_inbox(LEFT) / "receipts"
    receipts.rmdir()
    receipts.write_bytes(b"the station put a file where the server writes")
    left, right = upload_pair(ctx, T0, 0)
    report = InboxWatcher(ctx).run_once()
    assert sorted(report.stored) == sorted([left.capture_id, right.capture_id])
    assert [q["code"] for q in report.quarantined] == ["receipts_replaced"]
    assert receipts.is_dir() and (receipts / f"{left.capture_id}.json").is_file()
    kept = [p for p in ctx.paths.quarantine.rglob("*-receipts") if p.is_file()]
    assert [p.read_bytes() for p in kept] == [b"the station put a file where the server writes"]
    ctx.close()


def test_receipts_symlink_is_never_followed(tmp_path: Path) -> None:
    ctx = _sqlite(tmp_path)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    receipts = ctx.paths.station_inbox(LEFT) / "receipts"
    receipts.rmdir()
    receipts.symlink_to(outside, target_is_directory=True)
    up = upload(ctx, LEFT, T0, 1)
    report = InboxWatcher(ctx).run_once()
    assert report.stored == [up.capture_id] and [q["code"] for q in report.quarantined] == ["receipts_replaced"]
    assert list(outside.iterdir()) == [] and receipts.is_dir() and not receipts.is_symlink()
    ctx.close()


def test_a_value_no_column_can_hold_quarantines_that_document_only(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    ctx = _sqlite(tmp_path)
    folder = ctx.paths.station_inbox(LEFT) / "telemetry"
    folder.mkdir()
    names = [f"telemetry-{LEFT}-20260501T12{m:02d}00Z.json" for m in (10, 20, 30)]
    for i, name in enumerate(names):
        (folder / name).write_text(json.dumps(_telemetry(LEFT, f"2026-05-01T12:{10 + 10 * i}:00Z")))
    real = watcher_module.record_telemetry

    def record(sessions: Any, station: str, fields: dict[str, Any]) -> bool:
        if fields["t_utc"].minute == 20:
            raise OverflowError("Python int too large to convert to SQLite INTEGER")
        return real(sessions, station, fields)

    monkeypatch.setattr(watcher_module, "record_telemetry", record)
    up = upload(ctx, RIGHT, T0, 2)
    report = InboxWatcher(ctx).run_once()
    assert report.telemetry == 2 and report.stored == [up.capture_id]
    assert [(q["files"], q["code"]) for q in report.quarantined] == [(names[1], "bad_telemetry")]
    assert "OverflowError" in report.quarantined[0]["reason"]
    assert os.listdir(folder) == [] and report.problems == []
    ctx.close()


def test_a_server_fault_leaves_the_input_reports_it_once_and_retries(tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch,
                                                                      caplog: pytest.LogCaptureFixture,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    ctx = _sqlite(tmp_path)
    bad = upload(ctx, LEFT, T0, 3)
    good = [upload(ctx, LEFT, T0 + timedelta(minutes=1), 4), upload(ctx, RIGHT, T0, 5)]
    real = InboxWatcher._record
    broken = {"on": True}

    def record(self: InboxWatcher, station: str, image_path: Path, *args: Any) -> str:
        if broken["on"] and image_path.name == bad.image.name:
            raise OperationalError("INSERT", {}, Exception("disk I/O error"))
        return real(self, station, image_path, *args)

    monkeypatch.setattr(InboxWatcher, "_record", record)
    caplog.set_level("INFO", logger="server.ingest")
    for _ in range(2):
        report = InboxWatcher(ctx).run_once()
        assert report.quarantined == [] and bad.image.exists() and bad.sidecar.exists()
        assert [(p["station"], p["files"]) for p in report.problems] == [
            (LEFT, f"{bad.image.name}, {bad.sidecar.name}")]
    assert _count(ctx, Capture) == 2 and all(not u.image.exists() for u in good)
    assert [r.getMessage() for r in caplog.records].count("ingest_problem") == 1  # once, not on every pass
    status = read_status(ctx.paths.data_dir)
    assert status is not None and status["problem_count"] == 1 and "disk I/O error" in status["problems"][0]["error"]
    health = json.loads(health_body(ctx))
    assert health["status"] == "degraded" and health["ingest"]["problem_count"] == 1
    assert main(["server", "status", "--config", str(ctx.config_path)]) == 0
    assert json.loads(capsys.readouterr().out)["ingest_problems"] == 1
    broken["on"] = False
    report = InboxWatcher(ctx).run_once()
    assert report.stored == [bad.capture_id] and report.problems == []
    assert json.loads(health_body(ctx))["status"] == "ok"
    ctx.close()


def test_pairing_alerts_and_mail_run_when_ingest_fails(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ctx = _sqlite(tmp_path)
    upload_pair(ctx, T0, 0)
    InboxWatcher(ctx).run_once()

    def broken(self: InboxWatcher, now: Any = None) -> Any:
        raise RuntimeError("inbox unreadable")

    monkeypatch.setattr(InboxWatcher, "run_once", broken)
    report = tick(ctx, T0 + timedelta(minutes=30), process=False)
    assert report["errors"] == {"ingest": "RuntimeError: inbox unreadable"}
    assert report["new_epochs"] == [1]
    assert "notifications" in report and "mail" in report
    ctx.close()


@pytest.mark.parametrize("where", ["sidecar", "telemetry"])
def test_deeply_nested_documents_are_refused_not_crashing(tmp_path: Path, where: str) -> None:
    ctx = _sqlite(tmp_path)
    nested = b'{"a": ' * 5000 + b"1" + b"}" * 5000
    if where == "sidecar":
        bad = upload(ctx, LEFT, T0, 6)
        bad.sidecar.write_bytes(nested[:60_000] if len(nested) > 60_000 else nested)
        bad_files = {bad.image.name, bad.sidecar.name}
    else:
        folder = ctx.paths.station_inbox(LEFT) / "telemetry"
        folder.mkdir()
        doc = folder / f"telemetry-{LEFT}-20260501T120000Z.json"
        doc.write_bytes(nested)
        bad_files = {doc.name}
    good = upload(ctx, RIGHT, T0, 7)
    report = InboxWatcher(ctx).run_once()
    assert report.stored == [good.capture_id]
    assert {f for q in report.quarantined for f in q["files"].split(", ")} == bad_files
    assert all("nest" in q["reason"] or "deep" in q["reason"] for q in report.quarantined)
    assert _count(ctx, Quarantined) == 1
    ctx.close()


def test_telemetry_nan_inf_and_out_of_range_values_are_refused_with_the_field(tmp_path: Path) -> None:
    ctx = _sqlite(tmp_path)
    folder = ctx.paths.station_inbox(LEFT) / "telemetry"
    folder.mkdir()
    bodies = {
        "10": json.dumps(_telemetry(LEFT, "2026-05-01T12:10:00Z")).replace("12.4", "NaN"),
        "20": json.dumps(_telemetry(LEFT, "2026-05-01T12:20:00Z")).replace("12.4", "Infinity"),
        "30": json.dumps(_telemetry(LEFT, "2026-05-01T12:30:00Z", box_temperature_c=1e300)),
        "40": json.dumps(_telemetry(LEFT, "2026-05-01T12:40:00Z")),
    }
    for minute, body in bodies.items():
        (folder / f"telemetry-{LEFT}-20260501T12{minute}00Z.json").write_text(body)
    report = InboxWatcher(ctx).run_once()
    assert report.telemetry == 1
    reasons = sorted(q["reason"] for q in report.quarantined)
    assert len(reasons) == 3 and all(q["code"] == "bad_telemetry" for q in report.quarantined)
    assert any("box_temperature_c" in r for r in reasons)
    assert sum("battery_v" in r or "NaN" in r or "Infinity" in r for r in reasons) >= 2
    assert _count(ctx, Telemetry) == 1
    ctx.close()


def test_undecodable_file_names_are_quarantined_with_a_row(tmp_path: Path, db_url: str) -> None:
    ctx = make_server(tmp_path, db_url)
    inbox = os.fsencode(ctx.paths.station_inbox(LEFT))
    with open(os.path.join(inbox, b"bad\xff\xfename.jpg"), "wb") as handle:
        handle.write(b"x" * 10)
    ghost = os.path.join(os.fsencode(ctx.paths.inbox), b"ghost\xff")
    os.mkdir(ghost)
    good = upload(ctx, RIGHT, T0, 1)
    report = InboxWatcher(ctx).run_once()
    assert report.stored == [good.capture_id] and report.problems == []
    assert [(q["files"], q["code"]) for q in report.quarantined] == [("bad\\xff\\xfename.jpg", "odd_name")]
    with ctx.sessions() as s:
        row = s.scalars(select(Quarantined)).one()
        assert row.file_name == "bad\\xff\\xfename.jpg" and row.station_id == LEFT
    assert os.listdir(inbox) == [b"receipts"]
    ctx.close()
