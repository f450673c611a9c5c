"""What crosses between a station and the server: the capture sidecar, the receipt and the telemetry document.

Each is a JSON object with a `format_version`; readers refuse unknown fields, newer versions, duplicate keys,
NaN/Infinity and absurd nesting with a FormatError that names the field (deploy/station/PROTOCOL.md).
"""

from __future__ import annotations

import json
import re
from datetime import UTC, datetime
from typing import Annotated, Any, Literal, TypeVar

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_serializer,
    field_validator,
)

from shared.errors import FormatError
from shared.versions import document_version

_M = TypeVar("_M", bound=BaseModel)

SIDECAR_FORMAT_VERSION = 1
SIDECAR_SUFFIX = ".json"

ID_PATTERN = r"^[a-z0-9][a-z0-9_-]{0,31}$"
FILE_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$"
CAPTURE_ID_PATTERN = r"^\d{8}T\d{9}Z-[a-z0-9][a-z0-9_-]{0,31}-[a-z0-9][a-z0-9_-]{0,31}-\d{4}$"

Identifier = Annotated[str, Field(pattern=ID_PATTERN, description="lower-case letters, digits, _ and -")]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class ClockState(_Strict):
    """How far the station clock was from true time when the picture was taken."""

    offset_s: float = Field(allow_inf_nan=False, ge=-86400.0, le=86400.0,
                            description="station clock minus reference clock, seconds")
    synced: bool = Field(description="true when the last SNTP check succeeded within its tolerance")
    source: str | None = Field(default=None, max_length=255, description="SNTP server asked, if any")


class Exposure(_Strict):
    """Camera exposure settings as recorded by the camera."""

    iso: int = Field(gt=0, le=409600)
    aperture_f: float = Field(gt=0.0, le=128.0, allow_inf_nan=False, description="f-number")
    shutter_s: float = Field(gt=0.0, le=3600.0, allow_inf_nan=False, description="exposure time, seconds")
    focal_length_mm: float = Field(gt=0.0, le=2000.0, allow_inf_nan=False)


class ImageFile(_Strict):
    """The picture file this sidecar describes."""

    file_name: str = Field(pattern=FILE_NAME_PATTERN, description="bare file name, no folders")
    byte_size: int = Field(gt=0, le=2**34)
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$", description="lower-case hex SHA-256 of the file bytes")
    width_px: int = Field(gt=0, le=100_000)
    height_px: int = Field(gt=0, le=100_000)
    media_type: str = Field(default="image/jpeg", pattern=r"^image/(jpeg|tiff|png|x-canon-cr2|x-nikon-nef)$")


class SensorReadings(_Strict):
    """Box sensors read just before the capture; None when a sensor gave no valid reading."""

    battery_v: float | None = Field(default=None, ge=0.0, le=100.0, allow_inf_nan=False)
    box_temperature_c: float | None = Field(default=None, ge=-80.0, le=100.0, allow_inf_nan=False)
    camera_temperature_c: float | None = Field(default=None, ge=-80.0, le=100.0, allow_inf_nan=False)
    humidity_pct: float | None = Field(default=None, ge=0.0, le=100.0, allow_inf_nan=False)


class CaptureSidecar(_Strict):
    """Everything the server needs to trust, file and pair one picture."""

    format_version: int = Field(default=SIDECAR_FORMAT_VERSION, ge=1)
    station_id: Identifier
    camera_id: Identifier
    captured_at_utc: datetime = Field(description="UTC time of the exposure, ISO 8601 with milliseconds")
    capture_id: str = Field(pattern=CAPTURE_ID_PATTERN, description="sortable: UTC time, station, camera, seq")
    monotonic_s: float = Field(ge=0.0, allow_inf_nan=False, description="station monotonic clock at exposure")
    clock: ClockState
    exposure: Exposure
    image: ImageFile
    sensors: SensorReadings
    software_version: str = Field(min_length=1, max_length=64)

    @field_validator("captured_at_utc", mode="before")
    @classmethod
    def _parse_time(cls, value: Any) -> datetime:
        if isinstance(value, str):
            if not re.fullmatch(r"\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}(\.\d{1,6})?(Z|[+-]\d{2}:\d{2})", value):
                raise ValueError("expected ISO 8601 with a zone, e.g. 2026-05-01T12:00:00.000Z")
            value = datetime.fromisoformat(value.replace("Z", "+00:00"))
        if not isinstance(value, datetime):
            raise ValueError("expected an ISO 8601 time string")
        if value.tzinfo is None or value.utcoffset() is None:
            raise ValueError("naive time: a zone is required (UTC, ending in Z)")
        if value.utcoffset() != UTC.utcoffset(None):
            raise ValueError("time must be in UTC (offset +00:00 or Z)")
        return value.astimezone(UTC).replace(microsecond=(value.microsecond // 1000) * 1000)

    @field_serializer("captured_at_utc")
    def _write_time(self, value: datetime) -> str:
        return format_utc(value)

    @field_validator("capture_id")
    @classmethod
    def _check_capture_id(cls, value: str, info: ValidationInfo) -> str:
        """The capture id must carry the capture time, station and camera."""
        when, station, camera = (info.data.get(k) for k in ("captured_at_utc", "station_id", "camera_id"))
        if when is None or station is None or camera is None:
            return value
        expected_prefix = f"{compact_utc(when)}-{station}-{camera}-"
        if not value.startswith(expected_prefix):
            raise ValueError(f"must start with '{expected_prefix}' (capture time, station id, camera id)")
        return value


def format_utc(value: datetime) -> str:
    """Format an aware time as ISO 8601 UTC with milliseconds and a Z."""
    if value.tzinfo is None:
        raise ValueError("naive time: a zone is required")
    utc = value.astimezone(UTC)
    return utc.strftime("%Y-%m-%dT%H:%M:%S.") + f"{utc.microsecond // 1000:03d}Z"


def compact_utc(value: datetime) -> str:
    """The time part of a capture id: YYYYMMDDTHHMMSSmmmZ (sorts as text in time order)."""
    utc = value.astimezone(UTC)
    return utc.strftime("%Y%m%dT%H%M%S") + f"{utc.microsecond // 1000:03d}Z"


def make_capture_id(station_id: str, camera_id: str, captured_at_utc: datetime, sequence: int) -> str:
    """Build the unique, sortable capture id for one exposure."""
    if not 0 <= sequence <= 9999:
        raise ValueError(f"sequence {sequence} outside 0..9999")
    return f"{compact_utc(captured_at_utc)}-{station_id}-{camera_id}-{sequence:04d}"


def sidecar_name(image_file_name: str) -> str:
    """The sidecar's file name for a picture: the picture's name plus .json."""
    return image_file_name + SIDECAR_SUFFIX


def dump_sidecar(sidecar: CaptureSidecar) -> str:
    """Serialise a sidecar to its canonical JSON text (sorted keys, UTF-8, newline at the end)."""
    return json.dumps(sidecar.model_dump(mode="json"), sort_keys=True, indent=2) + "\n"


def load_sidecar(text: str | bytes, source: str = "sidecar") -> CaptureSidecar:
    """Parse and validate a sidecar; raise FormatError naming the field when it is refused."""
    return parse_document(CaptureSidecar, text, source, SIDECAR_FORMAT_VERSION)


MAX_JSON_DEPTH = 16


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


class _DuplicateKey(ValueError):
    def __init__(self, key: str) -> None:
        super().__init__(key)
        self.key = key


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def _depth(value: Any) -> int:
    depth, level = 0, [value]
    while level:
        depth += 1
        nxt: list[Any] = []
        for item in level:
            if isinstance(item, dict):
                nxt.extend(item.values())
            elif isinstance(item, list):
                nxt.extend(item)
        level = nxt
    return depth - 1


def parse_document(model: type[_M], text: str | bytes, source: str, supported: int) -> _M:
    """A JSON document from the other side: strict JSON object, format_version checked, then the model."""
    doc = parse_json_object(text, source)
    document_version(doc, source, supported)
    try:
        return model.model_validate(doc)
    except ValidationError as exc:
        raise validation_to_format_error(source, exc) from None


def parse_json_object(text: str | bytes, source: str, *, max_depth: int = MAX_JSON_DEPTH) -> dict[str, Any]:
    """Decode one JSON object strictly: no duplicate keys, no NaN/Infinity, at most max_depth levels."""
    try:
        data = json.loads(text, object_pairs_hook=_no_duplicates, parse_constant=_refuse_constant)
    except _DuplicateKey as exc:
        raise FormatError(source, exc.key, "duplicate key") from None
    except RecursionError:
        raise FormatError(source, "<document>", "nested too deeply") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise FormatError(source, "<document>", f"not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise FormatError(source, "<document>", "expected a JSON object")
    if _depth(data) > max_depth:
        raise FormatError(source, "<document>", f"nested deeper than {max_depth} levels")
    return data


def validation_to_format_error(source: str, exc: ValidationError) -> FormatError:
    """Turn pydantic's error into one FormatError that names the first bad field."""
    first = exc.errors()[0]
    field = ".".join(str(part) for part in first["loc"]) or "<document>"
    kind = first["type"]
    if kind == "extra_forbidden":
        problem = "unknown field"
    elif kind == "missing":
        problem = "missing"
    else:
        problem = f"{first['msg']} (got {first.get('input')!r})"
    more = len(exc.errors()) - 1
    if more:
        problem += f" (and {more} more problem{'s' if more > 1 else ''})"
    return FormatError(source, field, problem)


def _utc_time(value: Any) -> datetime:
    """An aware UTC time from ISO 8601 text ending in Z or +00:00 (or a datetime)."""
    if isinstance(value, str):
        if not re.fullmatch(r"\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}(\.\d{1,6})?(Z|[+-]\d{2}:\d{2})", value):
            raise ValueError("expected ISO 8601 with a zone, e.g. 2026-05-01T12:00:00.000Z")
        value = datetime.fromisoformat(value.replace("Z", "+00:00"))
    if not isinstance(value, datetime):
        raise ValueError("expected an ISO 8601 time string")
    if value.tzinfo is None or value.utcoffset() != UTC.utcoffset(None):
        raise ValueError("time must be in UTC (offset +00:00 or Z)")
    return value.astimezone(UTC)


# -- receipts: what the server did with one capture ------------------------------------------------------

RECEIPT_FORMAT_VERSION = 1
RECEIPT_DIR = "receipts"
ReceiptStatus = Literal["stored", "duplicate", "quarantined"]


class Receipt(_Strict):
    """receipts/<capture_id>.json, written by the server into the station's inbox."""

    format_version: int = Field(default=RECEIPT_FORMAT_VERSION, ge=1)
    capture_id: str = Field(pattern=CAPTURE_ID_PATTERN)
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$", description="SHA-256 of the picture bytes the server received")
    received_at_utc: datetime
    status: ReceiptStatus
    reason: str | None = Field(default=None, max_length=4000)

    @field_validator("received_at_utc", mode="before")
    @classmethod
    def _parse_time(cls, value: Any) -> datetime:
        return _utc_time(value)

    @field_serializer("received_at_utc")
    def _write_time(self, value: datetime) -> str:
        return format_utc(value)

    def confirms(self, sha256: str) -> bool:
        """True when the server holds exactly these bytes, so the station's copy may go."""
        return self.status in ("stored", "duplicate") and self.sha256 == sha256


def receipt_name(capture_id: str) -> str:
    """Path of a capture's receipt relative to the inbox."""
    return f"{RECEIPT_DIR}/{capture_id}.json"


def dump_receipt(receipt: Receipt) -> bytes:
    """A receipt's canonical JSON bytes."""
    return (json.dumps(receipt.model_dump(mode="json"), sort_keys=True) + "\n").encode()


def parse_receipt(data: str | bytes, source: str = "receipt") -> Receipt:
    """Parse and check a receipt; FormatError naming the field."""
    return parse_document(Receipt, data, source, RECEIPT_FORMAT_VERSION)


# -- telemetry: the station's status document, uploaded every few minutes --------------------------------

TELEMETRY_FORMAT_VERSION = 1
TELEMETRY_DIR = "telemetry"
TELEMETRY_NAME_PATTERN = r"^telemetry-[a-z0-9][a-z0-9_-]{0,31}-\d{8}T\d{6}Z\.json$"


class _Open(BaseModel):
    """A telemetry section: typed where the server reads it, strict about types, no unknown keys."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class TelemetrySensors(_Open):
    """The box sensors' last reading (ranges as in the sidecar's SensorReadings)."""

    battery_v: float | None = Field(default=None, ge=0.0, le=100.0, allow_inf_nan=False)
    box_temperature_c: float | None = Field(default=None, ge=-80.0, le=100.0, allow_inf_nan=False)
    camera_temperature_c: float | None = Field(default=None, ge=-80.0, le=100.0, allow_inf_nan=False)
    humidity_pct: float | None = Field(default=None, ge=0.0, le=100.0, allow_inf_nan=False)
    ok: bool = True
    error: str | None = Field(default=None, max_length=4000)


class TelemetryModem(_Open):
    """The GSM modem's last answers (3GPP TS 27.007: CSQ 0..31, 99 = unknown is sent as null)."""

    ok: bool
    csq: int | None = Field(default=None, ge=0, le=31)
    rssi_dbm: int | None = Field(default=None, ge=-113, le=-51)
    registration: str | None = Field(default=None, max_length=64)
    operator: str | None = Field(default=None, max_length=128)
    modem_clock: str | None = Field(default=None, max_length=64)
    error: str | None = Field(default=None, max_length=4000)


class TelemetryClock(_Open):
    """The station clock against SNTP: offset null when it was never checked."""

    offset_s: float | None = Field(default=None, ge=-86400.0, le=86400.0, allow_inf_nan=False)
    synced: bool
    source: str | None = Field(default=None, max_length=255)
    error: str | None = Field(default=None, max_length=4000)


class TelemetryQueue(_Open):
    """The spool: pictures waiting for upload and the space around them."""

    count: int = Field(ge=0, le=10_000_000)
    bytes: int = Field(ge=0, le=2**50)
    free_bytes: int = Field(ge=0, le=2**60)
    quota_bytes: int | None = Field(default=None, ge=0, le=2**60)
    fraction: float = Field(ge=0.0, le=1000.0, allow_inf_nan=False)


class TelemetrySpoolWrite(_Open):
    """The station's last failure to write a picture to its spool (disk full); absent once one is stored."""

    at_utc: str = Field(max_length=64)
    error: str = Field(max_length=4000)
    free_bytes: int | None = Field(default=None, ge=0, le=2**60)


class TelemetryDocument(_Open):
    """telemetry/telemetry-<station>-<YYYYMMDDTHHMMSSZ>.json: the station's status as the server stores it."""

    format_version: int = Field(default=TELEMETRY_FORMAT_VERSION, ge=1)
    kind: Literal["telemetry"] = "telemetry"
    station_id: Identifier
    updated_at_utc: datetime
    sensors: TelemetrySensors
    modem: TelemetryModem | None = None
    clock: TelemetryClock
    queue: TelemetryQueue
    spool_write: TelemetrySpoolWrite | None = None
    details: dict[str, Any] = Field(default_factory=dict,
                                    description="the rest of the station's status, for people (not read)")

    @field_validator("updated_at_utc", mode="before")
    @classmethod
    def _parse_time(cls, value: Any) -> datetime:
        return _utc_time(value)

    @field_serializer("updated_at_utc")
    def _write_time(self, value: datetime) -> str:
        return format_utc(value)


def dump_telemetry(doc: TelemetryDocument) -> str:
    """A telemetry document's canonical JSON text."""
    return json.dumps(doc.model_dump(mode="json"), sort_keys=True, allow_nan=False) + "\n"


def parse_telemetry(data: str | bytes, source: str = "telemetry") -> TelemetryDocument:
    """Parse and check a telemetry document; FormatError naming the field."""
    return parse_document(TelemetryDocument, data, source, TELEMETRY_FORMAT_VERSION)
