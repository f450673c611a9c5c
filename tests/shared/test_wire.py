"""The capture sidecar: round trips and refusals that name the field."""

from __future__ import annotations

import json
import re
from datetime import UTC, datetime, timedelta, timezone
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.errors import FormatError
from shared.versions import check_version, document_version
from shared.wire import (
    SIDECAR_FORMAT_VERSION,
    CaptureSidecar,
    Receipt,
    dump_receipt,
    dump_sidecar,
    dump_telemetry,
    load_sidecar,
    make_capture_id,
    parse_json_object,
    parse_receipt,
    parse_telemetry,
)

T0 = datetime(2026, 5, 1, 12, 0, 0, 250000, tzinfo=UTC)


def sidecar_dict(**overrides: Any) -> dict[str, Any]:
    """A valid sidecar as plain JSON data."""
    data: dict[str, Any] = {
        "format_version": 1,
        "station_id": "left",
        "camera_id": "cam",
        "capture_id": make_capture_id("left", "cam", T0, 7),
        "captured_at_utc": "2026-05-01T12:00:00.250Z",
        "monotonic_s": 12345.5,
        "clock": {"offset_s": 0.012, "synced": True, "source": "pool.ntp.example"},
        "exposure": {"iso": 100, "aperture_f": 8.0, "shutter_s": 0.004, "focal_length_mm": 50.0},
        "image": {"file_name": "20260501T120000250Z-left-cam-0007.jpg", "byte_size": 8_000_000,
                  "sha256": "ab" * 32, "width_px": 5616, "height_px": 3744},
        "sensors": {"battery_v": 12.6, "box_temperature_c": 8.5, "camera_temperature_c": 10.0,
                    "humidity_pct": 55.0},
        "software_version": "0.1.0",
    }
    data.update(overrides)
    return data


def test_valid_sidecar_round_trips() -> None:
    sidecar = load_sidecar(json.dumps(sidecar_dict()))
    assert sidecar.captured_at_utc == T0
    text = dump_sidecar(sidecar)
    assert '"captured_at_utc": "2026-05-01T12:00:00.250Z"' in text
    assert load_sidecar(text) == sidecar


@pytest.mark.parametrize(
    ("overrides", "field", "words"),
    [
        ({"colour": "red"}, "colour", "unknown field"),
        ({"format_version": SIDECAR_FORMAT_VERSION + 1}, "format_version", "newer than this reader"),
        ({"format_version": "1"}, "format_version", "integer"),
        ({"captured_at_utc": "2026-05-01T12:00:00.250"}, "captured_at_utc", "zone"),
        ({"captured_at_utc": "2026-05-01T14:00:00.250+02:00"}, "captured_at_utc", "UTC"),
        ({"captured_at_utc": "yesterday"}, "captured_at_utc", "ISO 8601"),
        ({"station_id": "Left Box"}, "station_id", "pattern"),
        ({"capture_id": "20260501T120000250Z-right-cam-0007"}, "capture_id", "must start with"),
        ({"monotonic_s": -1.0}, "monotonic_s", "greater than or equal"),
    ],
)
def test_bad_top_level_fields_are_refused_by_name(overrides: dict[str, Any], field: str, words: str) -> None:
    with pytest.raises(FormatError) as info:
        load_sidecar(json.dumps(sidecar_dict(**overrides)), source="x.jpg.json")
    assert info.value.field == field
    assert words in str(info.value)
    assert str(info.value).startswith("x.jpg.json: field ")


@pytest.mark.parametrize(
    ("section", "key", "value", "field"),
    [
        ("image", "sha256", "ab" * 31, "image.sha256"),
        ("image", "sha256", "AB" * 32, "image.sha256"),
        ("image", "file_name", "../../etc/passwd", "image.file_name"),
        ("image", "byte_size", 0, "image.byte_size"),
        ("image", "extra", 1, "image.extra"),
        ("exposure", "iso", 0, "exposure.iso"),
        ("sensors", "humidity_pct", 140.0, "sensors.humidity_pct"),
        ("clock", "synced", "yes", "clock.synced"),
    ],
)
def test_bad_nested_fields_are_refused_by_name(section: str, key: str, value: Any, field: str) -> None:
    data = sidecar_dict()
    data[section] = {**data[section], key: value}
    with pytest.raises(FormatError) as info:
        load_sidecar(json.dumps(data))
    assert info.value.field == field


def test_missing_field_is_named() -> None:
    data = sidecar_dict()
    del data["exposure"]
    with pytest.raises(FormatError, match="field 'exposure': missing"):
        load_sidecar(json.dumps(data))


@pytest.mark.parametrize("text", ["", "not json", "[1, 2]", '{"format_version": null}'])
def test_malformed_documents_are_refused(text: str) -> None:
    with pytest.raises(FormatError):
        load_sidecar(text)


times = st.datetimes(
    min_value=datetime(2000, 1, 1), max_value=datetime(2099, 12, 31), timezones=st.just(UTC)
).map(lambda t: t.replace(microsecond=(t.microsecond // 1000) * 1000))
ids = st.from_regex(r"[a-z0-9][a-z0-9_-]{0,15}", fullmatch=True)
finite = st.floats(min_value=-40.0, max_value=60.0, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(
    when=times, station=ids, camera=ids, seq=st.integers(0, 9999),
    offset=st.floats(-100.0, 100.0, allow_nan=False), synced=st.booleans(),
    iso=st.integers(1, 409600), sha=st.text("0123456789abcdef", min_size=64, max_size=64),
    temp=st.none() | finite, battery=st.none() | st.floats(0.0, 30.0),
)
def test_any_valid_sidecar_round_trips(
    when: datetime, station: str, camera: str, seq: int, offset: float, synced: bool, iso: int,
    sha: str, temp: float | None, battery: float | None,
) -> None:
    capture_id = make_capture_id(station, camera, when, seq)
    data = sidecar_dict(
        station_id=station, camera_id=camera, capture_id=capture_id,
        captured_at_utc=when.isoformat(), clock={"offset_s": offset, "synced": synced},
        sensors={"battery_v": battery, "box_temperature_c": temp},
    )
    data["image"] = {**data["image"], "sha256": sha, "file_name": capture_id + ".jpg"}
    data["exposure"] = {**data["exposure"], "iso": iso}
    first = load_sidecar(json.dumps(data))
    again = load_sidecar(dump_sidecar(first))
    assert again == first
    assert again.captured_at_utc == when


@settings(max_examples=100, deadline=None)
@given(hours=st.integers(-12, 14).filter(lambda h: h != 0), when=times)
def test_non_utc_offsets_are_refused(hours: int, when: datetime) -> None:
    local = when.astimezone(timezone(timedelta(hours=hours)))
    with pytest.raises(FormatError) as info:
        load_sidecar(json.dumps(sidecar_dict(captured_at_utc=local.isoformat())))
    assert info.value.field == "captured_at_utc"


@settings(max_examples=100, deadline=None)
@given(a=times, b=times, seq=st.integers(0, 9999))
def test_capture_ids_sort_in_time_order(a: datetime, b: datetime, seq: int) -> None:
    ida, idb = make_capture_id("s", "c", a, seq), make_capture_id("s", "c", b, seq)
    assert (ida < idb) == (a < b)


def test_model_is_immutable() -> None:
    sidecar = CaptureSidecar.model_validate(sidecar_dict())
    with pytest.raises(Exception, match="frozen"):
        sidecar.station_id = "right"  # type: ignore[misc]


# -- strict JSON, receipts, telemetry, versions ------------------------------------------------------------

CID = "20260501T120000000Z-left-cam-0007"


@pytest.mark.parametrize(("text", "problem"), [
    ('{"a": 1, "a": 2}', "field 'a': duplicate key"),
    ('{"a": NaN}', "not valid JSON"),
    ('{"a": Infinity}', "not valid JSON"),
    ("[1]", "expected a JSON object"),
    ('{"a": ' + "[" * 17 + "]" * 17 + "}", "nested deeper than 16"),
    ('{"a": ' + "[" * 200_000 + "]" * 200_000 + "}", "nested too deeply"),
])
def test_strict_json_refuses_what_python_json_accepts(text: str, problem: str) -> None:
    with pytest.raises(FormatError, match=re.escape(problem)):
        parse_json_object(text, "doc")


def test_receipt_round_trip_and_refusals() -> None:
    receipt = Receipt(capture_id=CID, sha256="a" * 64, received_at_utc="2026-05-01T12:00:03Z", status="stored")
    back = parse_receipt(dump_receipt(receipt))
    assert back == receipt and back.confirms("a" * 64) and not back.confirms("b" * 64)
    doc = json.loads(dump_receipt(receipt))
    for change, field in (({"format_version": 2}, "format_version"), ({"status": "kept"}, "status"),
                          ({"capture_id": "../x"}, "capture_id"), ({"extra": 1}, "extra"),
                          ({"received_at_utc": "2026-05-01T12:00:03"}, "received_at_utc")):
        with pytest.raises(FormatError, match=f"field '{field}'"):
            parse_receipt(json.dumps({**doc, **change}))


def _telemetry(**changes: object) -> dict[str, object]:
    doc: dict[str, object] = {
        "format_version": 1, "kind": "telemetry", "station_id": "box-left", "updated_at_utc": "2026-05-01T12:15:00Z",
        "sensors": {"battery_v": 12.4, "box_temperature_c": -9.5, "ok": True},
        "modem": {"ok": True, "csq": 17, "rssi_dbm": -79},
        "clock": {"offset_s": None, "synced": False},
        "queue": {"count": 2, "bytes": 20_000_000, "free_bytes": 10**9, "fraction": 0.1},
        "details": {"running": True},
    }
    doc.update(changes)
    return doc


def test_telemetry_round_trip() -> None:
    doc = parse_telemetry(json.dumps(_telemetry()))
    assert doc.clock.offset_s is None and doc.modem is not None and doc.modem.csq == 17
    assert parse_telemetry(dump_telemetry(doc)) == doc


@pytest.mark.parametrize(("changes", "field"), [
    ({"format_version": 2}, "format_version"),
    ({"sensors": {"battery_v": 1e308 * 10}}, "sensors.battery_v"),
    ({"sensors": {"battery_v": 250.0}}, "sensors.battery_v"),
    ({"modem": {"ok": True, "csq": 2**70}}, "modem.csq"),
    ({"clock": {"offset_s": 1e9, "synced": True}}, "clock.offset_s"),
    ({"queue": {"count": -1, "bytes": 0, "free_bytes": 0, "fraction": 0}}, "queue.count"),
    ({"updated_at_utc": "2026-05-01T12:15:00+02:00"}, "updated_at_utc"),
    ({"station_id": "../etc"}, "station_id"),
    ({"surprise": True}, "surprise"),
])
def test_telemetry_refuses_values_the_database_cannot_hold(changes: dict[str, object], field: str) -> None:
    text = json.dumps(_telemetry(**changes)).replace("Infinity", "1e999")
    with pytest.raises(FormatError, match=re.escape(f"field '{field}'")):
        parse_telemetry(text)


def test_one_version_check() -> None:
    assert check_version(1, "f", 1) == 1 and document_version({}, "f", 1, default=1) == 1
    for bad in (True, "1", 0, None, 1.0):
        with pytest.raises(FormatError, match="positive integer"):
            check_version(bad, "f", 1)
    with pytest.raises(FormatError, match="newer than this reader"):
        document_version({"format_version": 3}, "f", 2)
