"""The capture sidecar: round trips and refusals that name the field."""

from __future__ import annotations

import json
from datetime import UTC, datetime, timedelta, timezone
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.errors import FormatError
from shared.wire import (
    SIDECAR_FORMAT_VERSION,
    CaptureSidecar,
    dump_sidecar,
    load_sidecar,
    make_capture_id,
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
