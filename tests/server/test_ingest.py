"""Ingest: complete uploads are archived, recorded, acknowledged once; every bad input is quarantined."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select

from server.context import ServerContext
from server.db.models import Capture, Epoch, Quarantined, Telemetry
from server.ingest.imagecheck import ImageRefused, jpeg_header
from server.ingest.watcher import InboxWatcher
from server.pairing import pair_pending
from shared.wire import dump_telemetry
from tests.server.factory import (
    HEIGHT,
    STATIONS,
    T0,
    WIDTH,
    age_files,
    make_jpeg,
    make_server,
    sidecar_doc,
    upload,
    upload_pair,
)

LEFT = STATIONS["left"]


def _receipt(ctx: ServerContext, station: str, capture_id: str) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads((ctx.paths.inbox / station / "receipts" / f"{capture_id}.json").read_text())
    return doc


def _count(ctx: ServerContext, model: Any) -> int:
    with ctx.sessions() as s:
        return int(s.scalar(select(func.count()).select_from(model)) or 0)


def test_complete_pairs_are_stored_acknowledged_and_paired(tmp_path: Path, db_url: str) -> None:
    ctx = make_server(tmp_path, db_url)
    left, right = upload_pair(ctx, T0, 0)
    report = InboxWatcher(ctx).run_once()
    assert sorted(report.stored) == sorted([left.capture_id, right.capture_id])
    assert not left.image.exists() and not left.sidecar.exists()
    receipt = _receipt(ctx, LEFT, left.capture_id)
    assert receipt == {"format_version": 1, "capture_id": left.capture_id, "sha256": left.sha256,
                       "received_at_utc": receipt["received_at_utc"], "status": "stored", "reason": None}
    with ctx.sessions() as s:
        cap = s.scalar(select(Capture).where(Capture.capture_id == left.capture_id))
        assert cap is not None and cap.sha256 == left.sha256
        archived = ctx.paths.resolve(cap.archive_path)
        assert hashlib.sha256(archived.read_bytes()).hexdigest() == left.sha256
        assert archived.name.startswith(left.sha256)
        assert s.scalar(select(func.count()).select_from(Telemetry)) == 2
    assert pair_pending(ctx, T0 + timedelta(seconds=5)) != []
    with ctx.sessions() as s:
        epoch = s.scalars(select(Epoch)).one()
        assert epoch.complete and epoch.pair_dt_s == pytest.approx(0.3) and epoch.state == "queued"
    ctx.close()


def test_repeat_upload_is_acknowledged_not_duplicated(tmp_path: Path, db_url: str) -> None:
    ctx = make_server(tmp_path, db_url)
    first = upload(ctx, LEFT, T0, 1)
    InboxWatcher(ctx).run_once()
    again = upload(ctx, LEFT, T0, 1)
    assert again.sha256 == first.sha256
    report = InboxWatcher(ctx).run_once()
    assert report.duplicates == [first.capture_id] and report.stored == []
    assert _receipt(ctx, LEFT, first.capture_id)["status"] == "duplicate"
    assert _count(ctx, Capture) == 1
    assert not again.image.exists()
    ctx.close()


def test_chrooted_layout_uses_the_station_subdir(tmp_path: Path) -> None:
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}", ingest={"station_subdir": "inbox"})
    up = upload(ctx, LEFT, T0, 3)
    assert up.image.parent == ctx.paths.inbox / LEFT / "inbox"
    assert InboxWatcher(ctx).run_once().stored == [up.capture_id]
    assert (ctx.paths.inbox / LEFT / "inbox" / "receipts" / f"{up.capture_id}.json").is_file()
    ctx.close()


def test_incomplete_files_wait(tmp_path: Path) -> None:
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}")
    up = upload(ctx, LEFT, T0, 2)
    up.sidecar.unlink()
    part = up.image.with_name(up.image.name + ".json.part")
    part.write_text("{")
    report = InboxWatcher(ctx).run_once()
    assert report.waiting == 2 and report.stored == [] and report.quarantined == []
    assert up.image.exists() and part.exists()
    ctx.close()


# --- the bad-input corpus ---------------------------------------------------------------------------------

Case = Callable[[ServerContext, int], list[Path]]


def _bad_jpeg(ctx: ServerContext, seq: int, data: bytes, **over: Any) -> list[Path]:
    up = upload(ctx, LEFT, T0 + timedelta(minutes=seq), seq, data=data, **over)
    return [up.image, up.sidecar]


def _with_doc(ctx: ServerContext, seq: int, change: Callable[[dict[str, Any]], Any], *,
              station: str = LEFT, folder: str | None = None, raw: bytes | None = None) -> list[Path]:
    t = T0 + timedelta(minutes=seq)
    data = make_jpeg(seed=seq)
    name = f"case-{seq:03d}.jpg"
    doc = sidecar_doc(station, t, seq, data, name)
    change(doc)
    up = upload(ctx, station, t, seq, data=data, name=name, folder=folder, doc=doc)
    if raw is not None:
        up.sidecar.write_bytes(raw)
    return [up.image, up.sidecar]


def _patch_sof(data: bytes, width: int, height: int) -> bytes:
    i = next(i for i in range(2, len(data) - 1) if data[i] == 0xFF and data[i + 1] in (0xC0, 0xC1, 0xC2))
    return data[:i + 5] + height.to_bytes(2, "big") + width.to_bytes(2, "big") + data[i + 9:]


def _drop_sof(data: bytes) -> bytes:
    i = next(i for i in range(2, len(data) - 1) if data[i] == 0xFF and data[i + 1] in (0xC0, 0xC1, 0xC2))
    length = int.from_bytes(data[i + 2:i + 4], "big")
    return data[:i] + data[i + 2 + length:]


def _flip(data: bytes) -> bytes:
    mid = len(data) // 2
    return data[:mid] + bytes([data[mid] ^ 0x55]) + data[mid + 1:]


def _set(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    def change(doc: dict[str, Any]) -> None:
        keys = path.split(".")
        target = doc
        for k in keys[:-1]:
            target = target[k]
        if value is _DELETE:
            del target[keys[-1]]
        else:
            target[keys[-1]] = value
    return change


_DELETE = object()


def _odd_name(name: str) -> Case:
    def case(ctx: ServerContext, seq: int) -> list[Path]:
        path = ctx.paths.inbox / LEFT / name
        path.write_bytes(make_jpeg(seed=seq))
        return [path]
    return case


def _symlink(ctx: ServerContext, seq: int) -> list[Path]:
    target = ctx.paths.data_dir / "secret.txt"
    target.write_text("not yours")
    link = ctx.paths.inbox / LEFT / f"link-{seq}.jpg"
    link.symlink_to(target)
    return [link]


def _folder(ctx: ServerContext, seq: int) -> list[Path]:
    path = ctx.paths.inbox / LEFT / f"sub-{seq}"
    path.mkdir()
    (path / "x.jpg").write_bytes(b"x")
    return [path]


def _stray(ctx: ServerContext, seq: int) -> list[Path]:
    path = ctx.paths.inbox / f"stray-{seq}.jpg"
    path.write_bytes(b"stray")
    return [path]


def _stale(suffix: str, keep: str) -> Case:
    def case(ctx: ServerContext, seq: int) -> list[Path]:
        paths = _bad_jpeg(ctx, seq, make_jpeg(seed=seq))
        image, sidecar = paths
        if keep == "part":
            image.rename(image.with_name(image.name + suffix))
            sidecar.unlink()
            paths = [image.with_name(image.name + suffix)]
        elif keep == "image":
            sidecar.unlink()
            paths = [image]
        else:
            image.unlink()
            paths = [sidecar]
        age_files(paths, 3 * 86_400)
        return paths
    return case


def _padded(ctx: ServerContext, seq: int) -> list[Path]:
    data = make_jpeg(seed=seq) + b"\0" * 300_000
    return _bad_jpeg(ctx, seq, data)


def _other_camera(ctx: ServerContext, seq: int) -> list[Path]:
    from shared.wire import make_capture_id
    t = T0 + timedelta(minutes=seq)

    def change(doc: dict[str, Any]) -> None:
        doc["camera_id"] = "cam2"
        doc["capture_id"] = make_capture_id(LEFT, "cam2", t, seq)
    return _with_doc(ctx, seq, change)


def _other_station(ctx: ServerContext, seq: int) -> list[Path]:
    return _with_doc(ctx, seq, lambda d: None, station=STATIONS["right"], folder=LEFT)


def _unknown_station(ctx: ServerContext, seq: int) -> list[Path]:
    return _with_doc(ctx, seq, lambda d: None, station="box-ghost", folder="box-ghost")


def _duplicate_id(ctx: ServerContext, seq: int) -> list[Path]:
    t = T0 + timedelta(minutes=seq)
    first = upload(ctx, LEFT, t, seq, data=make_jpeg(seed=seq))
    InboxWatcher(ctx).run_once()
    assert not first.image.exists()
    second = upload(ctx, LEFT, t, seq, data=make_jpeg(seed=seq + 500))
    return [second.image, second.sidecar]


def _big_sidecar(ctx: ServerContext, seq: int) -> list[Path]:
    paths = _bad_jpeg(ctx, seq, make_jpeg(seed=seq))
    paths[1].write_text(paths[1].read_text() + " " * 70_000)
    return paths


CORPUS: dict[str, tuple[Case, str]] = {
    # first: it runs one ingest pass while building
    "duplicate_id_other_bytes": (_duplicate_id, "duplicate_id"),
    "truncated_half": (lambda c, s: _bad_jpeg(c, s, make_jpeg(seed=s)[: len(make_jpeg(seed=s)) // 2]), "bad_image"),
    "truncated_header": (lambda c, s: _bad_jpeg(c, s, make_jpeg(seed=s)[:120]), "bad_image"),
    "png_as_jpeg": (lambda c, s: _bad_jpeg(c, s, b"\x89PNG\r\n\x1a\n" + b"\0" * 200), "bad_image"),
    "random_bytes": (lambda c, s: _bad_jpeg(c, s, os.urandom(3000)), "bad_image"),
    "text_file": (lambda c, s: _bad_jpeg(c, s, b"hello, this is not a picture\n" * 10), "bad_image"),
    "no_frame_header": (lambda c, s: _bad_jpeg(c, s, _drop_sof(make_jpeg(seed=s))), "bad_image"),
    "broken_marker": (lambda c, s: _bad_jpeg(c, s, make_jpeg(seed=s)[:2] + b"\x00\x00" + make_jpeg(seed=s)[4:]),
                      "bad_image"),
    "wrong_size_picture": (lambda c, s: _bad_jpeg(c, s, make_jpeg(WIDTH * 2, HEIGHT, seed=s),
                                                  ), "wrong_dimensions"),
    "bomb_header": (lambda c, s: _bad_jpeg(c, s, _patch_sof(make_jpeg(seed=s), 60000, 60000)), "wrong_dimensions"),
    "sidecar_dims_differ": (lambda c, s: _with_doc(c, s, _set("image.width_px", WIDTH + 1)), "wrong_dimensions"),
    "tiff_declared": (lambda c, s: _with_doc(c, s, _set("image.media_type", "image/tiff")), "bad_image"),
    "over_byte_cap": (_padded, "too_large"),
    "size_mismatch": (lambda c, s: _with_doc(c, s, _set("image.byte_size", 99)), "size_mismatch"),
    "hash_mismatch": (lambda c, s: _with_doc(c, s, _set("image.sha256", "0" * 64)), "hash_mismatch"),
    "bit_flip": (lambda c, s: _flip_case(c, s), "hash_mismatch"),
    "unknown_station": (_unknown_station, "unknown_station"),
    "wrong_station": (_other_station, "wrong_station"),
    "unknown_camera": (_other_camera, "unknown_camera"),
    "name_mismatch": (lambda c, s: _with_doc(c, s, _set("image.file_name", "other.jpg")), "name_mismatch"),
    "not_json": (lambda c, s: _with_doc(c, s, lambda d: None, raw=b"{not json"), "bad_sidecar"),
    "json_array": (lambda c, s: _with_doc(c, s, lambda d: None, raw=b"[1, 2]"), "bad_sidecar"),
    "missing_field": (lambda c, s: _with_doc(c, s, _set("exposure", _DELETE)), "bad_sidecar"),
    "extra_field": (lambda c, s: _with_doc(c, s, _set("surprise", 1)), "bad_sidecar"),
    "newer_sidecar": (lambda c, s: _with_doc(c, s, _set("format_version", 2)), "newer_sidecar"),
    "naive_time": (lambda c, s: _with_doc(c, s, lambda d: d.update(
        captured_at_utc=d["captured_at_utc"].rstrip("Z"))), "bad_sidecar"),
    "id_time_mismatch": (lambda c, s: _with_doc(c, s, lambda d: d.update(
        captured_at_utc="2030-01-01T00:00:00.000Z")), "bad_sidecar"),
    "traversal_in_sidecar": (lambda c, s: _with_doc(c, s, _set("image.file_name", "../../etc/passwd")),
                             "bad_sidecar"),
    "binary_sidecar": (lambda c, s: _with_doc(c, s, lambda d: None, raw=b"\xff\xfe{}"), "bad_sidecar"),
    "sidecar_too_large": (_big_sidecar, "sidecar_too_large"),
    "clock_not_synced": (lambda c, s: _with_doc(c, s, _set("clock.synced", False)), "clock_not_synced"),
    "clock_offset": (lambda c, s: _with_doc(c, s, _set("clock.offset_s", 4.5)), "clock_offset"),
    "space_in_name": (_odd_name("bad name.jpg"), "odd_name"),
    "hidden_name": (_odd_name(".hidden.jpg"), "odd_name"),
    "dotdot_name": (_odd_name("..evil.jpg"), "odd_name"),
    "unicode_name": (_odd_name("bild-\u00e4.jpg"), "odd_name"),
    "long_name": (_odd_name("a" * 200 + ".jpg"), "odd_name"),
    "shell_name": (_odd_name("x;rm -rf.jpg"), "odd_name"),
    "symlink": (_symlink, "not_regular"),
    "folder": (_folder, "not_regular"),
    "stray_at_root": (_stray, "stray_file"),
    "abandoned_part": (_stale(".part", "part"), "abandoned_part"),
    "picture_without_sidecar": (_stale("", "image"), "no_sidecar"),
    "sidecar_without_picture": (_stale("", "sidecar"), "sidecar_alone"),
}


def _flip_case(ctx: ServerContext, seq: int) -> list[Path]:
    data = make_jpeg(seed=seq)
    paths = _bad_jpeg(ctx, seq, data)
    paths[0].write_bytes(_flip(data))
    return paths


def _tree_bytes(paths: list[Path]) -> int:
    total = 0
    for p in paths:
        if p.is_dir() and not p.is_symlink():
            total += sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
        else:
            total += os.lstat(p).st_size
    return total


def test_bad_input_corpus_is_quarantined_with_reasons(tmp_path: Path) -> None:
    assert len(CORPUS) >= 30
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}", ingest={"max_image_bytes": 200_000})
    made: dict[str, list[Path]] = {}
    sizes: dict[str, int] = {}
    for seq, (name, (case, _code)) in enumerate(CORPUS.items(), start=100):
        made[name] = case(ctx, seq)
        sizes[name] = _tree_bytes(made[name])
    good = upload_pair(ctx, T0 + timedelta(hours=5), 9000)
    report = InboxWatcher(ctx).run_once()
    assert sorted(report.stored) == sorted(u.capture_id for u in good)
    by_file = {}
    for entry in report.quarantined:
        for f in entry["files"].split(", "):
            by_file[f] = entry
    for name, paths in made.items():
        expected = CORPUS[name][1]
        for p in paths:
            assert not os.path.lexists(p), f"{name}: {p.name} still in the inbox"
            assert by_file[p.name]["code"] == expected, f"{name}: got {by_file[p.name]}"
            assert by_file[p.name]["reason"]
    # nothing lost: every refused byte sits in quarantine with a reason.json
    folders = [d for d in ctx.paths.quarantine.rglob("*") if d.is_dir() and (d / "reason.json").exists()]
    stored_bytes = sum(f.stat().st_size for d in folders for f in d.iterdir()
                       if f.name != "reason.json" and not f.is_symlink() and f.is_file())
    stored_bytes += sum(os.lstat(f).st_size for d in folders for f in d.iterdir() if f.is_symlink())
    stored_bytes += sum(g.stat().st_size for d in folders for f in d.iterdir() if f.is_dir() for g in f.rglob("*")
                        if g.is_file())
    assert stored_bytes == sum(sizes.values())
    assert _count(ctx, Quarantined) == len(report.quarantined)
    reasons = [json.loads((d / "reason.json").read_text()) for d in folders]
    assert all(r["format_version"] == 1 and r["reason"] and r["files"] for r in reasons)
    # refused captures with a readable id got a 'quarantined' receipt; the station keeps its copy
    seq = 100 + list(CORPUS).index("hash_mismatch")
    receipt = _receipt(ctx, LEFT, sidecar_doc(LEFT, T0 + timedelta(minutes=seq), seq, b"x", "n")["capture_id"])
    assert receipt["status"] == "quarantined" and receipt["reason"].startswith("hash_mismatch")
    # the inbox holds only the receipts folder now
    assert sorted(os.listdir(ctx.paths.inbox / LEFT)) == ["receipts"]
    ctx.close()


def test_corpus_subset_on_both_backends(tmp_path: Path, db_url: str) -> None:
    ctx = make_server(tmp_path, db_url)
    for seq, name in enumerate(["duplicate_id_other_bytes", "hash_mismatch", "truncated_half",
                                "newer_sidecar", "unknown_station"], start=10):
        CORPUS[name][0](ctx, seq)
    report = InboxWatcher(ctx).run_once()
    codes = sorted(q["code"] for q in report.quarantined)
    assert codes == sorted(["hash_mismatch", "duplicate_id", "bad_image", "newer_sidecar", "unknown_station"])
    assert _count(ctx, Quarantined) == 5 and _count(ctx, Capture) == 1
    ctx.close()


def test_jpeg_header_skips_exif_thumbnail() -> None:
    main = make_jpeg(640, 480, seed=1)
    thumb = make_jpeg(64, 48, seed=2)
    payload = b"Exif\0\0" + thumb
    app1 = b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload
    data = main[:2] + app1 + main[2:]
    header = jpeg_header(data, data[-64:])
    assert (header.width_px, header.height_px) == (640, 480)
    with pytest.raises(ImageRefused, match="end-of-image"):
        jpeg_header(data[:-10], data[-74:-10])


def _telemetry_doc(station: str, stamp: str, battery: float) -> dict[str, Any]:
    """A status document as the station daemon writes it (station/daemon.py telemetry_document)."""
    from station.daemon import telemetry_document

    status = {"station_id": station, "updated_at_utc": stamp, "running": True, "pid": 4242,
              "sensors": {"battery_v": battery, "box_temperature_c": 21.5, "camera_temperature_c": 24.0,
                          "humidity_pct": 55.0, "ok": True, "error": None},
              "modem": {"ok": True, "csq": 17, "rssi_dbm": -79, "registration": "home"},
              "clock": {"offset_s": 0.012, "synced": True, "source": "pool.ntp.org", "error": None},
              "queue": {"count": 0, "bytes": 0, "free_bytes": 10**9, "quota_bytes": None, "fraction": 0.0},
              "evictions": 0}
    doc: dict[str, Any] = json.loads(dump_telemetry(telemetry_document(status)))
    return doc


def test_station_telemetry_documents_become_rows(tmp_path: Path, db_url: str) -> None:
    ctx = make_server(tmp_path, db_url)
    folder = ctx.paths.station_inbox(LEFT) / "telemetry"
    folder.mkdir()
    good = folder / f"telemetry-{LEFT}-20260501T121500Z.json"
    good.write_text(json.dumps(_telemetry_doc(LEFT, "2026-05-01T12:15:00.000Z", 11.9)))
    (folder / f"telemetry-{LEFT}-20260501T123000Z.json.part").write_text("{")
    bad = folder / f"telemetry-{LEFT}-20260501T124500Z.json"
    bad.write_text(json.dumps({**_telemetry_doc(LEFT, "2026-05-01T12:45:00Z", 12.0), "kind": "other"}))
    report = InboxWatcher(ctx).run_once()
    assert report.telemetry == 1 and [q["code"] for q in report.quarantined] == ["bad_telemetry"]
    assert not good.exists() and (ctx.paths.data_dir / "telemetry" / LEFT / good.name).is_file()
    # the same document again (a station resend) adds nothing
    good.write_text(json.dumps(_telemetry_doc(LEFT, "2026-05-01T12:15:00.000Z", 11.9)))
    assert InboxWatcher(ctx).run_once().telemetry == 0
    with ctx.sessions() as s:
        rows = s.scalars(select(Telemetry).where(Telemetry.source == "telemetry")).all()
        assert len(rows) == 1 and rows[0].battery_v == 11.9 and rows[0].signal_csq == 17
        assert rows[0].clock_offset_s == pytest.approx(0.012)
    assert sorted(os.listdir(folder)) == [f"telemetry-{LEFT}-20260501T123000Z.json.part"]
    ctx.close()


def test_two_ingesters_at_once_store_each_capture_once(tmp_path: Path) -> None:
    import threading

    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}")
    ups = [u for i in range(10) for u in upload_pair(ctx, T0 + timedelta(minutes=i), i)]
    other = ServerContext(ctx.config, ctx.site, ctx.config_path)
    errors: list[BaseException] = []

    def run(c: ServerContext) -> None:
        try:
            InboxWatcher(c).run_once()
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(c,)) for c in (ctx, other)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    InboxWatcher(ctx).run_once()
    with ctx.sessions() as s:
        rows = s.execute(select(Capture.capture_id)).scalars().all()
    assert sorted(rows) == sorted(u.capture_id for u in ups)
    assert _count(ctx, Quarantined) == 0
    other.close()
    ctx.close()


def test_a_full_spool_on_the_box_raises_spool_full_and_clears_when_pictures_fit_again(tmp_path: Path) -> None:
    from server.alerts.engine import evaluate
    from server.db.models import Alert

    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}")
    folder = ctx.paths.station_inbox(LEFT) / "telemetry"
    folder.mkdir()
    full = _telemetry_doc(LEFT, "2026-05-01T12:15:00.000Z", 12.4)
    full["spool_write"] = {"at_utc": "2026-05-01T12:14:02Z", "free_bytes": 310_000,
                           "error": "[Errno 28] No space left on device: '/var/spool/slopewatch/x.jpg.part'"}
    (folder / f"telemetry-{LEFT}-20260501T121500Z.json").write_text(json.dumps(full))
    assert InboxWatcher(ctx).run_once().telemetry == 1
    evaluate(ctx, T0 + timedelta(minutes=20))
    with ctx.sessions() as s:
        alert = s.scalar(select(Alert).where(Alert.key == f"spool_full/{LEFT}"))
        assert alert is not None and alert.active
        assert "No space left" in alert.message and "0.3 MB free" in alert.message
    (folder / f"telemetry-{LEFT}-20260501T123000Z.json").write_text(
        json.dumps(_telemetry_doc(LEFT, "2026-05-01T12:30:00.000Z", 12.4)))
    assert InboxWatcher(ctx).run_once().telemetry == 1
    evaluate(ctx, T0 + timedelta(minutes=35))
    with ctx.sessions() as s:
        alert = s.scalar(select(Alert).where(Alert.key == f"spool_full/{LEFT}"))
        assert alert is not None and not alert.active
    ctx.close()
