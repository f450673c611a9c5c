"""Station telemetry documents: inbox `telemetry/telemetry-<station>-<time>.json` -> telemetry rows.

The station writes its status document there every few minutes (deploy/station/PROTOCOL.md): sensors,
modem, clock. Each document becomes one row (idempotent on station and time) and is then moved to
DATA_DIR/telemetry/<station>/ (kept, never deleted); a refused one goes to quarantine with its reason.
"""

from __future__ import annotations

import json
import os
import re
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import select

from server.db.models import Station, Telemetry
from server.db.session import transaction
from shared.fsutil import fsync_dir

TELEMETRY_DIR = "telemetry"
TELEMETRY_FORMAT_VERSION = 1
MAX_BYTES = 1 << 20
_NAME = re.compile(r"^telemetry-[a-z0-9][a-z0-9_-]{0,31}-\d{8}T\d{6}Z\.json$")


class TelemetryRefused(ValueError):
    """A telemetry document is malformed; the message says why."""


def _number(doc: dict[str, Any], *path: str) -> float | None:
    value: Any = doc
    for key in path:
        if not isinstance(value, dict):
            return None
        value = value.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value)


def parse_telemetry(raw: bytes, station: str, name: str) -> dict[str, Any]:
    """Check one document and pick the fields the server keeps."""
    if not _NAME.fullmatch(name):
        raise TelemetryRefused(f"telemetry file name {name!r} is not telemetry-<station>-<YYYYMMDDTHHMMSSZ>.json")
    try:
        doc = json.loads(raw)
    except (ValueError, UnicodeDecodeError) as exc:
        raise TelemetryRefused(f"not valid JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("kind") != "telemetry":
        raise TelemetryRefused("expected a JSON object with \"kind\": \"telemetry\"")
    version = doc.get("format_version", 1)
    if not isinstance(version, int) or version > TELEMETRY_FORMAT_VERSION:
        raise TelemetryRefused(f"format_version {version!r} is newer than this server reads")
    if doc.get("station_id", station) != station:
        raise TelemetryRefused(f"document names station {doc.get('station_id')!r}, inbox is {station!r}")
    stamp = doc.get("updated_at_utc")
    try:
        t = datetime.fromisoformat(str(stamp).replace("Z", "+00:00"))
    except ValueError:
        raise TelemetryRefused(f"updated_at_utc {stamp!r} is not an ISO 8601 time") from None
    if t.tzinfo is None:
        raise TelemetryRefused("updated_at_utc has no time zone")
    csq = _number(doc, "modem", "csq")
    return {"t_utc": t.astimezone(UTC), "battery_v": _number(doc, "sensors", "battery_v"),
            "box_temperature_c": _number(doc, "sensors", "box_temperature_c"),
            "camera_temperature_c": _number(doc, "sensors", "camera_temperature_c"),
            "humidity_pct": _number(doc, "sensors", "humidity_pct"),
            "signal_csq": int(csq) if csq is not None else None,
            "clock_offset_s": _number(doc, "clock", "offset_s")}


def record_telemetry(sessions: Any, station: str, fields: dict[str, Any]) -> bool:
    """Insert one row unless the same station and time is there already; True when inserted."""
    with transaction(sessions) as session:
        exists = session.scalar(select(Telemetry.id).where(Telemetry.station_id == station,
                                                           Telemetry.source == "telemetry",
                                                           Telemetry.t_utc == fields["t_utc"]))
        if exists is not None:
            return False
        session.add(Telemetry(station_id=station, source="telemetry", **fields))
        row = session.get(Station, station)
        if row is not None and (row.last_telemetry_at is None or row.last_telemetry_at < fields["t_utc"]):
            row.last_telemetry_at = fields["t_utc"]
        return True


def keep(path: Path, store: Path) -> None:
    """Move a processed document out of the inbox into the telemetry store."""
    store.mkdir(parents=True, exist_ok=True)
    os.replace(path, store / path.name)
    fsync_dir(store)
    fsync_dir(path.parent)
