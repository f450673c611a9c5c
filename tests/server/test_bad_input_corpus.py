"""The bad-input corpus of issue #24: over a hundred inputs a broken box or an attacker sends, across ingest,
telemetry, configuration, REST and the pipeline CLI. For each: the expected refusal with a reason, nothing
lost (every refused byte is in quarantine, with its receipt hashing what arrived), and no other input held up
(the good uploads mixed in are stored in the same pass, the good requests answered).

The soak at the end: two stations (their real spool and uploader over the folder transport), one sending a bad
file every tenth upload, 200 uploads, each valid one stored by the pass that follows its arrival and removed
from its box by the receipt, each refused one kept on its box, marked quarantined."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import func, select

from server.api.app import create_app
from server.api.deps import FailureLimiter
from server.context import ServerContext
from server.db.models import Capture, Epoch, Quarantined
from server.ingest.watcher import InboxWatcher
from server.pairing import pair_pending
from shared.cli import main
from shared.config import ConfigError, load_config
from shared.config.context import check_context
from shared.config.server import ServerConfig
from shared.config.site import SiteConfig
from shared.config.station import StationConfig
from shared.wire import make_capture_id
from tests.server.factory import (
    STATIONS,
    T0,
    LiveServer,
    age_files,
    make_jpeg,
    make_server,
    sidecar_doc,
    site_text,
    upload,
)
from tests.server.test_ingest import CORPUS as BASE_CORPUS
from tests.server.test_ingest import _bad_jpeg, _set, _telemetry_doc, _tree_bytes, _with_doc

LEFT, RIGHT = STATIONS["left"], STATIONS["right"]
INSTALLED = datetime(2026, 4, 1, tzinfo=UTC)
Case = Callable[[ServerContext, int], list[Path]]


# -- ingest: pictures and sidecars ------------------------------------------------------------------------------

def _raw_sidecar(edit: Callable[[str], str]) -> Case:
    """A valid upload whose sidecar text is then edited (NaN, duplicate keys, ... are not JSON dumps can write)."""
    def case(ctx: ServerContext, seq: int) -> list[Path]:
        paths = _with_doc(ctx, seq, lambda d: None)
        paths[1].write_text(edit(paths[1].read_text()))
        return paths
    return case


def _nested_sidecar(ctx: ServerContext, seq: int) -> list[Path]:
    return _with_doc(ctx, seq, lambda d: None, raw=b'{"format_version": 1, "x": ' + b"[" * 3000 + b"]" * 3000 + b"}")


def _at(t: datetime) -> Case:
    def case(ctx: ServerContext, seq: int) -> list[Path]:
        up = upload(ctx, LEFT, t + timedelta(milliseconds=seq), seq)
        return [up.image, up.sidecar]
    return case


def _scan_cut(data: bytes) -> bytes:
    sos = data.index(b"\xff\xda")
    return data[: sos + (len(data) - sos) // 2] + b"\xff\xd9"


def _stray_marker(data: bytes) -> bytes:
    sos = data.index(b"\xff\xda")
    mid = sos + (len(data) - sos) // 2
    return data[:mid] + b"\xff\xd3" + data[mid:]


def _corrupt(damage: Callable[[bytes], bytes]) -> Case:
    """The camera wrote damaged scan data: the sidecar's hash matches, the header is fine, the decoder is not."""
    return lambda c, s: _bad_jpeg(c, s, damage(make_jpeg(seed=s)))


def _receipts_file(ctx: ServerContext, seq: int) -> list[Path]:
    receipts = ctx.paths.station_inbox(RIGHT) / "receipts"
    if receipts.is_dir():
        receipts.rmdir()
    receipts.write_bytes(b"not a folder")
    return [receipts]


def _telemetry_file(ctx: ServerContext, seq: int) -> list[Path]:
    path = ctx.paths.station_inbox(RIGHT) / "telemetry"
    path.write_bytes(b"a file where the telemetry folder belongs")
    age_files([path], 3 * 86_400)
    return [path]


def _png_declared(ctx: ServerContext, seq: int) -> list[Path]:
    return _with_doc(ctx, seq, _set("image.media_type", "image/png"))


INGEST_CASES: dict[str, tuple[Case, str]] = {
    **BASE_CORPUS,
    "nested_sidecar": (_nested_sidecar, "bad_sidecar"),
    "nan_battery": (_raw_sidecar(lambda t: t.replace('"battery_v": 12.6', '"battery_v": NaN')), "bad_sidecar"),
    "infinite_offset": (_raw_sidecar(lambda t: t.replace('"offset_s": 0.05', '"offset_s": Infinity')), "bad_sidecar"),
    "minus_infinity": (_raw_sidecar(lambda t: t.replace('"humidity_pct": 40.0', '"humidity_pct": -Infinity')),
                       "bad_sidecar"),
    "overflowing_literal": (_raw_sidecar(lambda t: t.replace('"shutter_s": 0.004', '"shutter_s": 1e400')),
                            "bad_sidecar"),
    "duplicate_key": (_raw_sidecar(lambda t: t.replace("{", '{"station_id": "box-right", ', 1)), "bad_sidecar"),
    "battery_1e308": (lambda c, s: _with_doc(c, s, _set("sensors.battery_v", 1e308)), "bad_sidecar"),
    "temperature_minus_300": (lambda c, s: _with_doc(c, s, _set("sensors.box_temperature_c", -300.0)),
                              "bad_sidecar"),
    "byte_size_2_70": (lambda c, s: _with_doc(c, s, _set("image.byte_size", 2**70)), "bad_sidecar"),
    "byte_size_zero": (lambda c, s: _with_doc(c, s, _set("image.byte_size", 0)), "bad_sidecar"),
    "negative_width": (lambda c, s: _with_doc(c, s, _set("image.width_px", -1)), "bad_sidecar"),
    "huge_iso": (lambda c, s: _with_doc(c, s, _set("exposure.iso", 2**80)), "bad_sidecar"),
    "monotonic_nan": (_raw_sidecar(lambda t: t.replace('"monotonic_s": ', '"monotonic_s": NaN, "x_": ', 1)),
                      "bad_sidecar"),
    "sha_uppercase": (lambda c, s: _with_doc(c, s, lambda d: d["image"].update(sha256=d["image"]["sha256"].upper())),
                      "bad_sidecar"),
    "utf16_sidecar": (lambda c, s: _with_doc(c, s, lambda d: None, raw=json.dumps({"a": 1}).encode("utf-16")),
                      "bad_sidecar"),
    "nul_in_sidecar": (lambda c, s: _with_doc(c, s, lambda d: None, raw=b'{"format_version": 1\x00}'), "bad_sidecar"),
    "empty_sidecar": (lambda c, s: _with_doc(c, s, lambda d: None, raw=b""), "bad_sidecar"),
    "sidecar_null": (lambda c, s: _with_doc(c, s, lambda d: None, raw=b"null"), "bad_sidecar"),
    "capture_id_slash": (lambda c, s: _with_doc(c, s, _set("capture_id", "../../x")), "bad_sidecar"),
    "future_2099": (_at(datetime(2099, 1, 1, tzinfo=UTC)), "time_in_future"),
    "future_one_hour": (_at(datetime.now(UTC).replace(microsecond=0) + timedelta(hours=1)), "time_in_future"),
    "before_installation": (_at(INSTALLED - timedelta(days=30)), "before_installation"),
    "corrupt_scan_cut": (_corrupt(_scan_cut), "corrupt_image"),
    "corrupt_stray_marker": (_corrupt(_stray_marker), "corrupt_image"),
    "png_declared_jpeg_bytes": (_png_declared, "bad_image"),
    "zero_byte_picture": (lambda c, s: _bad_jpeg(c, s, b""), "bad_sidecar"),
    "receipts_replaced": (_receipts_file, "receipts_replaced"),
    "telemetry_as_file": (_telemetry_file, "no_sidecar"),
}


# -- ingest: telemetry documents --------------------------------------------------------------------------------

def _tele(edit: Callable[[dict[str, Any]], Any] | None = None, *, raw: Callable[[str], str] | None = None,
          stamp: datetime | None = None, name: str | None = None) -> Case:
    def case(ctx: ServerContext, seq: int) -> list[Path]:
        t = stamp or (T0 + timedelta(minutes=seq))
        text_t = t.strftime("%Y-%m-%dT%H:%M:%SZ")
        doc = _telemetry_doc(LEFT, text_t, 12.0)
        if edit is not None:
            edit(doc)
        body = json.dumps(doc)
        if raw is not None:
            body = raw(body)
        folder = ctx.paths.station_inbox(LEFT) / "telemetry"
        folder.mkdir(exist_ok=True)
        path = folder / (name or f"telemetry-{LEFT}-{t.strftime('%Y%m%dT%H%M%SZ')}.json")
        path.write_text(body)
        return [path]
    return case


def _tele_link(ctx: ServerContext, seq: int) -> list[Path]:
    folder = ctx.paths.station_inbox(LEFT) / "telemetry"
    folder.mkdir(exist_ok=True)
    path = folder / f"telemetry-{LEFT}-20260501T0000{seq % 60:02d}Z.json"
    path.symlink_to("/etc/hostname")
    return [path]


def _tele_folder(ctx: ServerContext, seq: int) -> list[Path]:
    folder = ctx.paths.station_inbox(LEFT) / "telemetry"
    folder.mkdir(exist_ok=True)
    path = folder / f"telemetry-{LEFT}-20260501T0001{seq % 60:02d}Z.json"
    path.mkdir()
    (path / "inner.json").write_text("{}")
    return [path]


def _sensor(key: str, value: Any) -> Callable[[dict[str, Any]], None]:
    return lambda d: d["sensors"].__setitem__(key, value)


TELEMETRY_CASES: dict[str, tuple[Case, str]] = {
    "tele_nan_battery": (_tele(raw=lambda t: t.replace('"battery_v": 12.0', '"battery_v": NaN')), "bad_telemetry"),
    "tele_infinity": (_tele(raw=lambda t: t.replace('"battery_v": 12.0', '"battery_v": Infinity')), "bad_telemetry"),
    "tele_minus_infinity": (_tele(raw=lambda t: t.replace('"box_temperature_c": 21.5',
                                                          '"box_temperature_c": -Infinity')), "bad_telemetry"),
    "tele_overflowing_literal": (_tele(raw=lambda t: t.replace('"offset_s": 0.012', '"offset_s": 1e400')),
                                 "bad_telemetry"),
    "tele_battery_1e308": (_tele(_sensor("battery_v", 1e308)), "bad_telemetry"),
    "tele_temperature_minus_300": (_tele(_sensor("box_temperature_c", -300.0)), "bad_telemetry"),
    "tele_humidity_150": (_tele(_sensor("humidity_pct", 150.0)), "bad_telemetry"),
    "tele_csq_99": (_tele(lambda d: d["modem"].__setitem__("csq", 99)), "bad_telemetry"),
    "tele_csq_2_70": (_tele(lambda d: d["modem"].__setitem__("csq", 2**70)), "bad_telemetry"),
    "tele_queue_negative": (_tele(lambda d: d["queue"].__setitem__("count", -1)), "bad_telemetry"),
    "tele_nested": (_tele(raw=lambda t: '{"format_version": 1, "x": ' + "[" * 3000 + "]" * 3000 + "}"),
                    "bad_telemetry"),
    "tele_duplicate_key": (_tele(raw=lambda t: t.replace("{", '{"station_id": "box-right", ', 1)), "bad_telemetry"),
    "tele_wrong_station": (_tele(lambda d: d.__setitem__("station_id", RIGHT)), "bad_telemetry"),
    "tele_bad_name": (_tele(name="status.json"), "bad_telemetry"),
    "tele_future_2199": (_tele(stamp=datetime(2199, 1, 1, tzinfo=UTC)), "time_in_future"),
    "tele_before_installation": (_tele(stamp=INSTALLED - timedelta(days=1)), "before_installation"),
    "tele_not_json": (_tele(raw=lambda t: "{not json"), "bad_telemetry"),
    "tele_array": (_tele(raw=lambda t: "[1, 2, 3]"), "bad_telemetry"),
    "tele_newer_version": (_tele(lambda d: d.__setitem__("format_version", 99)), "bad_telemetry"),
    "tele_unknown_field": (_tele(lambda d: d.__setitem__("surprise", True)), "bad_telemetry"),
    "tele_wrong_kind": (_tele(lambda d: d.__setitem__("kind", "status")), "bad_telemetry"),
    "tele_naive_time": (_tele(raw=lambda t: t.replace('Z"', '"', 1)), "bad_telemetry"),
    "tele_too_large": (_tele(raw=lambda t: t + " " * (1 << 20)), "bad_telemetry"),
    "tele_binary": (_tele(raw=lambda t: "\x00\x01\x02"), "bad_telemetry"),
    "tele_symlink": (_tele_link, "bad_telemetry"),
    "tele_folder": (_tele_folder, "bad_telemetry"),
}


def _quarantined_bytes(quarantine: Path) -> int:
    total = 0
    for folder in quarantine.rglob("*"):
        if not (folder.is_dir() and (folder / "reason.json").exists()):
            continue
        for entry in folder.iterdir():
            if entry.name == "reason.json":
                continue
            total += _tree_bytes([entry])
    return total


def test_ingest_and_telemetry_corpus(tmp_path: Path) -> None:
    cases = {**INGEST_CASES, **TELEMETRY_CASES}
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}", ingest={"max_image_bytes": 200_000})
    ctx.site.installed_utc = INSTALLED
    made: dict[str, list[Path]] = {}
    sizes: dict[str, int] = {}
    good: list[str] = []
    for seq, (name, (case, _code)) in enumerate(cases.items(), start=100):
        made[name] = case(ctx, seq)
        sizes[name] = _tree_bytes(made[name])
        if seq % 10 == 0:  # good uploads from both stations mixed in between the bad ones
            for station in (LEFT, RIGHT):
                good.append(upload(ctx, station, T0 + timedelta(hours=3, minutes=seq), 5000 + seq).capture_id)
    good_tele = _tele(stamp=T0 + timedelta(hours=7))(ctx, 0)
    report = InboxWatcher(ctx).run_once()
    assert sorted(report.stored) == sorted(good), "a good upload was held up"
    assert report.telemetry == 1 and not good_tele[0].exists()
    assert report.problems == []
    by_file: dict[str, dict[str, str]] = {}
    for entry in report.quarantined:
        for f in entry["files"].split(", "):
            by_file.setdefault(f, entry)
    for name, paths in made.items():
        expected = cases[name][1]
        for p in paths:
            if name == "receipts_replaced":
                assert p.is_dir(), "the receipts folder was not recreated"
            else:
                assert not os.path.lexists(p), f"{name}: {p.name} still in the inbox"
            assert by_file[p.name]["code"] == expected, f"{name}: got {by_file[p.name]}"
            assert len(by_file[p.name]["reason"]) > 10
    # nothing lost: every refused byte sits in quarantine beside a reason.json
    assert _quarantined_bytes(ctx.paths.quarantine) == sum(sizes.values())
    with ctx.sessions() as s:
        assert s.scalar(select(func.count()).select_from(Quarantined)) == len(report.quarantined)
        assert s.scalar(select(func.count()).select_from(Capture)) == len(good) + 1  # + duplicate_id's first
    # each quarantined capture's receipt carries the hash of the picture that arrived (in quarantine now)
    checked = 0
    for reason_path in ctx.paths.quarantine.rglob("reason.json"):
        reason = json.loads(reason_path.read_text())
        if not (reason.get("capture_id") and reason.get("sha256")):
            continue
        picture = reason_path.parent / reason["files"][0]["stored_as"]
        assert hashlib.sha256(picture.read_bytes()).hexdigest() == reason["sha256"]
        receipts = ctx.paths.station_inbox(reason["station_folder"]) / "receipts"
        receipt = json.loads((receipts / f"{reason['capture_id']}.json").read_text())
        assert receipt["status"] == "quarantined" and receipt["sha256"] == reason["sha256"]
        checked += 1
    assert checked >= 20
    # a second pass finds nothing more to do
    again = InboxWatcher(ctx).run_once()
    assert again.quarantined == [] and again.stored == [] and again.problems == []
    ctx.close()


# -- configuration ------------------------------------------------------------------------------------------------

STATION = 'station_id = "left"\n[camera]\ntype = "fake"\n'
RULE = '[[alerts.rules]]\nname = "r1"\nquantity = "displacement"\nalert = 0.1\n'


def _site(old: str, new: str) -> str:
    text = site_text()
    assert old in text
    return text.replace(old, new, 1)


CONFIG_CASES: list[tuple[str, str, str, list[str]]] = [
    # (file, text, site text or "", parts the message must hold)
    ("server.toml", "listen_port = 70000\n", "", ["listen_port", "70000"]),
    ("server.toml", "listen_prot = 80\n", "", ["listen_prot", "unknown key"]),
    ("server.toml", "[ingest]\npoll_interval_s = inf\n", "", ["ingest.poll_interval_s", "inf"]),
    ("server.toml", "[ingest]\nclock_tolerance_s = nan\n", "", ["ingest.clock_tolerance_s", "nan"]),
    ("server.toml", "[ingest]\nstale_part_s = -1.0\n", "", ["ingest.stale_part_s", "-1.0"]),
    ("server.toml", "[pairing]\ntolerance_s = inf\n", "", ["pairing.tolerance_s"]),
    ("server.toml", "[processing]\nlease_s = inf\n", "", ["processing.lease_s"]),
    ("server.toml", "[alerts]\nrepeat_interval_s = inf\n", "", ["alerts.repeat_interval_s"]),
    ("server.toml", "[alerts.health]\noffline_h = inf\n", "", ["alerts.health.offline_h"]),
    ("server.toml", "[alerts.health]\ntemperature_min_c = 80.0\n", "", ["temperature_min_c 80"]),
    ("server.toml", "[alerts.smtp]\nport = 0\n", "", ["alerts.smtp.port"]),
    ("server.toml", RULE, "", ["exactly one of point or zone"]),
    ("server.toml", RULE + 'point = "p1"\nzone = "lobe"\n', "", ["exactly one of point or zone"]),
    ("server.toml", RULE.replace("alert = 0.1", "alert = 0.1\nattention = 0.5") + 'point = "p1"\n', "",
     ["must rise"]),
    ("server.toml", RULE + 'point = "p9"\n', site_text(), ["alerts.rules.0.point", "'p9'"]),
    ("server.toml", RULE + 'zone = "toe"\n', site_text(), ["alerts.rules.0.zone", "'toe'"]),
    ("server.toml", '[pairing]\nleft_camera = "west"\n', site_text(), ["pairing.left_camera", "'west'"]),
    ("server.toml", '[pairing]\nright_camera = "east"\n', site_text(), ["pairing.right_camera", "'east'"]),
    ("server.toml", '[pairing]\nright_camera = "left"\n', site_text(), ["pairing.right_camera", "another camera"]),
    ("server.toml", "this is = not toml = at all\n", "", ["not valid TOML"]),
    ("site.toml", _site('station_id = "box-right"', 'station_id = "box-left"'), "", ["'box-left'", "station_id"]),
    ("site.toml", _site("fx_px = 200.0", "fx_px = -200.0"), "", ["cameras.left.fx_px", "-200.0"]),
    ("site.toml", _site("fx_px = 200.0", "fx_px = inf"), "", ["cameras.left.fx_px", "inf"]),
    ("site.toml", _site("x_m = 0.0", "x_m = nan"), "", ["virtual_points.0.x_m", "nan"]),
    ("site.toml", _site("cx_px = 80.0", "cx_px = 8000.0"), "", ["principal point", "8000.0"]),
    ("site.toml", _site('site_id = "testslope"', 'site_id = "testslope"\ndepth_range_m = [900.0, 300.0]'), "",
     ["depth_range_m"]),
    ("site.toml", _site('site_id = "testslope"', 'site_id = "testslope"\ninstalled_utc = 2026-04-01T00:00:00'), "",
     ["installed_utc", "zone"]),
    ("site.toml", _site('site_id = "testslope"', 'site_id = "../etc"'), "", ["site_id", "../etc"]),
    ("site.toml", _site("width_px = 160", "width_px = 0"), "", ["cameras.left.width_px", "0"]),
    ("station.toml", STATION + '[upload]\nwindows_utc = ["10:00-10:00"]\n', "", ["upload.windows_utc", "empty"]),
    ("station.toml", STATION + '[upload]\nwindows_utc = ["25:00-26:00"]\n', "", ["upload.windows_utc", "25:00"]),
    ("station.toml", STATION + '[upload]\nwindows_utc = ["23:00-24:30"]\n', "", ["upload.windows_utc", "24:30"]),
    ("station.toml", STATION + "[rules]\nmin_temperature_c = 40.0\nmax_temperature_c = 0.0\n", "",
     ["rules", "min_temperature_c 40"]),
    ("station.toml", STATION + "[upload]\nreceipt_wait_s = inf\n", "", ["upload.receipt_wait_s", "inf"]),
    ("station.toml", STATION + "[schedule]\nclock_check_interval_min = inf\n", "",
     ["schedule.clock_check_interval_min"]),
    ("station.toml", STATION + "[spool]\nhigh_water_fraction = nan\n", "", ["spool.high_water_fraction"]),
    ("station.toml", 'station_id = "left"\n[camera]\ntype = "webcam"\n', "", ["camera", "webcam"]),
    ("station.toml", 'station_id = "Left Box"\n[camera]\ntype = "fake"\n', "", ["station_id", "Left Box"]),
]


@pytest.mark.parametrize(("name", "text", "site", "parts"), CONFIG_CASES,
                         ids=[f"{i:02d}-{c[0]}" for i, c in enumerate(CONFIG_CASES)])
def test_configuration_corpus(tmp_path: Path, name: str, text: str, site: str, parts: list[str]) -> None:
    path = tmp_path / name
    path.write_text(text)
    model = {"server.toml": ServerConfig, "site.toml": SiteConfig, "station.toml": StationConfig}[name]
    with pytest.raises(ConfigError) as info:
        config = load_config(path, model)  # type: ignore[type-var]
        if site:
            site_path = tmp_path / "site.toml"
            site_path.write_text(site)
            assert isinstance(config, ServerConfig)
            check_context(config, load_config(site_path, SiteConfig), str(path), str(site_path))
    message = str(info.value)
    assert str(path) in message and "Traceback" not in message
    for part in parts:
        assert part in message, message
    assert path.read_text() == text  # the file is left as it was


# -- REST ---------------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def rest(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ServerContext, httpx.Client, Any, dict[str, str]]]:
    from server.tokens import create_token

    tmp = tmp_path_factory.mktemp("rest")
    ctx = make_server(tmp, f"sqlite:///{tmp / 's.db'}")
    for i in range(2):
        for station in (LEFT, RIGHT):
            upload(ctx, station, T0 + timedelta(hours=i, seconds=0.2 if station == RIGHT else 0), i)
    InboxWatcher(ctx).run_once()
    pair_pending(ctx, T0 + timedelta(hours=3))
    tokens = {"read": create_token(ctx, "r", "read"), "admin": create_token(ctx, "a", "admin")}
    app = create_app(ctx)
    with LiveServer(app) as live, httpx.Client(base_url=live.url, timeout=10.0) as client:
        yield ctx, client, app, tokens
    ctx.close()


REST_CASES: list[tuple[str, str, str, int, str]] = [
    # (method, path, token, status, reason part)
    ("GET", "/api/v1/epochs", "none", 401, "missing token"),
    ("GET", "/api/v1/epochs", "basic", 401, "missing token"),
    ("GET", "/api/v1/epochs", "wrong", 401, "unknown"),
    ("GET", "/api/v1/epochs", "empty", 401, "missing token"),
    ("GET", "/api/v1/quarantine", "read", 403, "admin"),
    ("POST", "/api/v1/epochs/1/reprocess", "read", 403, "admin"),
    ("GET", "/api/v1/stations/box-left/telemetry?until=0.5", "read", 422, "until"),
    ("GET", "/api/v1/stations/box-left/telemetry?since=1700000000", "read", 422, "since"),
    ("GET", "/api/v1/stations/box-left/telemetry?since=yesterday", "read", 422, "since"),
    ("GET", "/api/v1/stations/box-left/telemetry?since=2026-05-01T00:00:00", "read", 422, "time zone"),
    ("GET", "/api/v1/stations/box-left/telemetry?until=2026-02-30T00:00:00Z", "read", 422, "until"),
    ("GET", "/api/v1/stations/box-left/telemetry?limit=0", "read", 422, "limit"),
    ("GET", "/api/v1/stations/box-left/telemetry?limit=99999999999", "read", 422, "limit"),
    ("GET", "/api/v1/stations/box-ghost/telemetry", "read", 404, "box-ghost"),
    ("GET", "/api/v1/stations/..%2F..%2Fetc/telemetry", "read", 404, ""),
    ("GET", "/api/v1/stations/" + "a" * 65 + "/telemetry", "read", 422, "station_id"),
    ("GET", "/api/v1/points/p9/series", "read", 404, "p9"),
    ("GET", "/api/v1/points/p1/series?format=xml", "read", 422, "format"),
    ("GET", "/api/v1/points/p1/series?until=0.5", "read", 422, "until"),
    ("GET", "/api/v1/epochs/0", "read", 422, "epoch_id"),
    ("GET", "/api/v1/epochs/abc", "read", 422, "epoch_id"),
    ("GET", f"/api/v1/epochs/{2**70}", "read", 422, "epoch_id"),
    ("GET", "/api/v1/epochs/999", "read", 404, "999"),
    ("GET", "/api/v1/epochs/1/products/..%2F..%2Fserver.toml", "read", 422, "path.name"),
    ("GET", "/api/v1/epochs/1/products/nothing.png", "read", 404, "nothing.png"),
    ("GET", "/api/v1/epochs?limit=-5", "read", 422, "limit"),
    ("GET", "/api/v1/alerts?notifications=5000", "read", 422, "notifications"),
    ("POST", "/api/v1/epochs/999/reference", "admin", 404, "999"),
]


@pytest.mark.parametrize(("method", "path", "token", "status", "part"), REST_CASES,
                         ids=[f"{i:02d}-{c[3]}" for i, c in enumerate(REST_CASES)])
def test_rest_corpus(rest: tuple[ServerContext, httpx.Client, Any, dict[str, str]], method: str, path: str,
                     token: str, status: int, part: str) -> None:
    ctx, client, app, tokens = rest
    app.state.auth_failures = FailureLimiter()  # each case on its own (the limit itself: test_access.py)
    fixed = {"none": {}, "basic": {"Authorization": "Basic dXNlcjpwdw=="}, "empty": {"Authorization": "Bearer"},
             "wrong": {"Authorization": "Bearer swr_guess"}}
    headers = fixed[token] if token in fixed else {"Authorization": f"Bearer {tokens[token]}"}
    with ctx.sessions() as s:
        epochs_before = s.scalar(select(func.count()).select_from(Epoch))
    r = client.request(method, path, headers=headers)
    assert r.status_code == status, r.text
    reason = r.json()["error"]["reason"]
    assert part in reason, reason
    # nothing changed and the next good request is answered
    with ctx.sessions() as s:
        assert s.scalar(select(func.count()).select_from(Epoch)) == epochs_before
    ok = client.get("/api/v1/stations", headers={"Authorization": f"Bearer {tokens['read']}"})
    assert ok.status_code == 200 and len(ok.json()) == 2


# -- the pipeline CLI ------------------------------------------------------------------------------------------------

def _pipeline(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    from shared.log import setup_logging

    setup_logging("warning")  # onto this test's stderr (an earlier test's capture may be closed)
    try:
        code = main(["pipeline", *args])
    except SystemExit as exc:  # argparse refusals
        code = int(exc.code or 0)
    return code, capsys.readouterr().err


CLI_CASES: list[tuple[list[str], str]] = [
    (["coregister", "{tmp}/missing-ref.tif", "{tmp}/missing-dem.tif", "--out", "{tmp}/out"], "missing-ref.tif"),
    (["coregister", "{tmp}/text.tif", "{tmp}/text.tif", "--out", "{tmp}/out"], "text.tif"),
    (["stabilise", "--reference", "{tmp}/missing.jpg", "--image", "{tmp}/a.jpg", "--focal-px", "900"], "missing.jpg"),
    (["stabilise", "--reference", "{tmp}/text.tif", "--image", "{tmp}/text.tif", "--focal-px", "900"], "text.tif"),
    (["stabilise", "--reference", "{tmp}/a.jpg", "--image", "{tmp}/a.jpg"], "--focal-px"),
    (["disparity", "{tmp}/missing-l.png", "{tmp}/missing-r.png", "--range", "0", "64", "--out", "{tmp}/out.pfm"],
     "missing-l.png"),
    (["disparity", "{tmp}/a.jpg", "{tmp}/a.jpg", "--range", "zero", "64", "--out", "{tmp}/out.pfm"], "--range"),
    (["surface", "--site", "{tmp}/missing-site.toml", "--left", "{tmp}/a.jpg", "--right", "{tmp}/a.jpg", "--out",
      "{tmp}/out"], "missing-site.toml"),
    (["change", "--site", "{tmp}/missing-site.toml", "--reference", "{tmp}/r", "--epoch", "{tmp}/e", "--out",
      "{tmp}/out"], "missing-site.toml"),
    (["resect", "--site", "{tmp}/site.toml", "--camera", "nope", "--gcps", "{tmp}/missing-gcps.csv",
      "--image-points", "{tmp}/missing-img.csv"], "'nope'"),
    (["resect", "--site", "{tmp}/site.toml", "--camera", "left", "--gcps", "{tmp}/missing-gcps.csv",
      "--image-points", "{tmp}/missing-img.csv"], "missing-gcps.csv"),
    (["reference", "show", "--file", "{tmp}/missing-refs.json"], "missing-refs.json"),
    (["no-such-command"], "no-such-command"),
    (["stabilise", "--reference", "{tmp}/a.jpg", "--image", "{tmp}/a.jpg", "--model", "affine"], "affine"),
]


@pytest.mark.parametrize(("args", "part"), CLI_CASES, ids=[f"{i:02d}-{c[0][0]}" for i, c in enumerate(CLI_CASES)])
def test_pipeline_cli_corpus(tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], part: str) -> None:
    (tmp_path / "text.tif").write_text("not a raster\n")
    (tmp_path / "a.jpg").write_bytes(make_jpeg(seed=1))
    (tmp_path / "site.toml").write_text(site_text())
    before = sorted(p.name for p in tmp_path.iterdir())
    code, err = _pipeline([a.replace("{tmp}", str(tmp_path)) for a in args], capsys)
    assert code != 0
    assert part in err and "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written, nothing removed


def test_the_corpus_holds_over_a_hundred_inputs() -> None:
    total = len(INGEST_CASES) + len(TELEMETRY_CASES) + len(CONFIG_CASES) + len(REST_CASES) + len(CLI_CASES)
    assert total >= 100, total
    assert min(len(INGEST_CASES), len(TELEMETRY_CASES), len(CONFIG_CASES), len(REST_CASES), len(CLI_CASES)) >= 10


# -- the soak -------------------------------------------------------------------------------------------------------

class _Box:
    """One station as it runs: its spool and its uploader over the folder transport into the server's inbox."""

    def __init__(self, root: Path, station: str, inbox: Path) -> None:
        from shared.config.station import SpoolSection, UploadSection
        from station.spool import Spool
        from station.transport_folder import FolderTransport
        from station.uploader import Uploader

        self.station = station
        self.spool = Spool(root / station, SpoolSection())
        self.uploader = Uploader(self.spool, lambda: FolderTransport(inbox),
                                 UploadSection(transport={"type": "folder", "path": str(inbox)}))

    def capture(self, t: datetime, seq: int, data: bytes) -> str:
        """Store one capture in the spool as the daemon does (temp picture, then commit with its sidecar)."""
        from shared.wire import CaptureSidecar

        name = f"{make_capture_id(self.station, 'cam', t, seq)}.jpg"
        temp = self.spool.temp_path(name)
        temp.write_bytes(data)
        sidecar = CaptureSidecar.model_validate(sidecar_doc(self.station, t, seq, data, name))
        return self.spool.commit(temp, sidecar).capture_id


def _inject_bad(ctx: ServerContext, seq: int) -> None:
    """What a broken box sends that its own spool would never write (NaN sensors, absurd nesting)."""
    t = T0 + timedelta(minutes=seq)
    if (seq // 10) % 2 == 0:
        up = upload(ctx, LEFT, t, seq)
        up.sidecar.write_text(up.sidecar.read_text().replace('"battery_v": 12.6', '"battery_v": NaN'))
    else:
        folder = ctx.paths.station_inbox(LEFT) / "telemetry"
        folder.mkdir(exist_ok=True)
        (folder / f"telemetry-{LEFT}-{t.strftime('%Y%m%dT%H%M%SZ')}.json").write_text(
            '{"format_version": 1, "x": ' + "[" * 2000 + "]" * 2000 + "}")


def test_soak_two_stations_one_bad_file_in_ten(tmp_path: Path) -> None:
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}")
    boxes = {st: _Box(tmp_path / "boxes", st, ctx.paths.station_inbox(st)) for st in (LEFT, RIGHT)}
    watcher = InboxWatcher(ctx)
    sent: dict[str, int] = {}  # valid capture id -> the round it was uploaded in
    stored_in: dict[str, int] = {}
    bad_in_spool: list[str] = []
    uploads = bad = 0
    for round_no in range(50):  # 4 uploads a round: 200
        made: dict[str, str] = {}
        for _ in range(4):
            seq = uploads
            uploads += 1
            station = LEFT if seq % 2 == 0 else RIGHT
            t = T0 + timedelta(minutes=seq, seconds=0.2 if station == RIGHT else 0)
            if station == LEFT and seq % 10 == 0:
                bad += 1
                kind = (seq // 10) % 4
                if kind == 0:  # the camera wrote damaged scan data; the box hashed what it got
                    bad_in_spool.append(boxes[LEFT].capture(t, seq, _scan_cut(make_jpeg(seed=seq))))
                elif kind == 1:  # the box clock jumped to 2099
                    bad_in_spool.append(boxes[LEFT].capture(datetime(2099, 1, 1, tzinfo=UTC) + timedelta(
                        minutes=seq), seq, make_jpeg(seed=seq)))
                else:
                    _inject_bad(ctx, seq)
                continue
            made[boxes[station].capture(t, seq, make_jpeg(seed=seq))] = station
        for box in boxes.values():
            result = box.uploader.run_round()
            assert result.error is None, result.error
        sent.update({cid: round_no for cid in made})
        report = watcher.run_once()
        assert report.problems == []
        stored_in.update({cid: round_no for cid in report.stored})
    for box in boxes.values():  # the last receipts
        assert box.uploader.run_round().error is None
    assert uploads == 200 and bad == 20
    assert sorted(stored_in) == sorted(sent), "a valid upload was lost"
    late = {cid: stored_in[cid] - sent[cid] for cid in sent if stored_in[cid] != sent[cid]}
    assert late == {}, f"valid uploads delayed beyond one ingest pass: {late}"
    # every valid capture left both spools on its receipt; the refused ones wait on the box, marked quarantined
    assert [c.capture_id for c in boxes[RIGHT].spool.captures()] == []
    left = boxes[LEFT].spool
    assert sorted(c.capture_id for c in left.captures()) == sorted(bad_in_spool)
    assert all(left.state(cid)["quarantined"] for cid in bad_in_spool)
    with ctx.sessions() as s:
        assert s.scalar(select(func.count()).select_from(Capture)) == 180
        assert s.scalar(select(func.count()).select_from(Quarantined)) == bad
    leftovers = [n for st in (LEFT, RIGHT) for n in os.listdir(ctx.paths.station_inbox(st))
                 if n not in ("receipts", "telemetry")]
    assert leftovers == []
    ctx.close()


@pytest.mark.parametrize("damage", ["truncated", "flipped"])
def test_a_picture_damaged_on_the_way_is_sent_again_and_stored(tmp_path: Path, damage: str) -> None:
    """The receipt hashes the bytes that arrived, so the box sees the mismatch and resends from byte 0
    (deploy/station/PROTOCOL.md) instead of marking a good picture quarantined forever."""
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}")
    box = _Box(tmp_path / "boxes", LEFT, ctx.paths.station_inbox(LEFT))
    cid = box.capture(T0, 1, make_jpeg(seed=1))
    assert box.uploader.run_round().uploaded == [cid]
    arrived = ctx.paths.station_inbox(LEFT) / f"{cid}.jpg"
    data = arrived.read_bytes()
    arrived.write_bytes(data[:-500] if damage == "truncated" else data[:900] + bytes([data[900] ^ 1]) + data[901:])
    first = InboxWatcher(ctx).run_once()
    assert [q["code"] for q in first.quarantined] == [{"truncated": "size_mismatch", "flipped": "hash_mismatch"}[
        damage]]
    box.uploader.run_round()  # reads the receipt: other bytes arrived -> sends again, from zero
    assert not box.spool.state(cid)["quarantined"]
    second = InboxWatcher(ctx).run_once()
    assert second.stored == [cid]
    assert box.uploader.run_round().confirmed == [cid] and box.spool.captures() == []
    ctx.close()
