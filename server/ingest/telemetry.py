"""Station telemetry documents: inbox `telemetry/telemetry-<station>-<time>.json` -> telemetry rows.

The station writes its status document there every few minutes (deploy/station/PROTOCOL.md): sensors,
modem, clock. Each document becomes one row (idempotent on station and time) and is then moved to
DATA_DIR/telemetry/<station>/ (kept, never deleted); a refused one goes to quarantine with its reason.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from sqlalchemy import select

from server.db.models import Station, Telemetry
from server.db.session import transaction
from shared.errors import FormatError
from shared.fsutil import fsync_dir, move_path
from shared.wire import TELEMETRY_NAME_PATTERN
from shared.wire import parse_telemetry as wire_parse_telemetry

MAX_BYTES = 1 << 20


class TelemetryRefused(ValueError):
    """A telemetry document is refused; the message says why, the code is the quarantine code."""

    def __init__(self, reason: str, code: str = "bad_telemetry") -> None:
        super().__init__(reason)
        self.code = code


def parse_telemetry(raw: bytes, station: str, name: str) -> dict[str, Any]:
    """Check one document (shared/wire.py TelemetryDocument) and pick the fields the server keeps."""
    if not re.fullmatch(TELEMETRY_NAME_PATTERN, name):
        raise TelemetryRefused(f"telemetry file name {name!r} is not telemetry-<station>-<YYYYMMDDTHHMMSSZ>.json")
    try:
        doc = wire_parse_telemetry(raw, name)
    except FormatError as exc:
        raise TelemetryRefused(str(exc)) from None
    if doc.station_id != station:
        raise TelemetryRefused(f"document names station {doc.station_id!r}, inbox is {station!r}")
    return {"t_utc": doc.updated_at_utc, "battery_v": doc.sensors.battery_v,
            "box_temperature_c": doc.sensors.box_temperature_c,
            "camera_temperature_c": doc.sensors.camera_temperature_c, "humidity_pct": doc.sensors.humidity_pct,
            "signal_csq": doc.modem.csq if doc.modem is not None else None, "clock_offset_s": doc.clock.offset_s,
            "spool_write_error": doc.spool_write.error if doc.spool_write is not None else None,
            "spool_free_bytes": doc.spool_write.free_bytes if doc.spool_write is not None else None}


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
    move_path(path, store / path.name)
    fsync_dir(store)
    fsync_dir(path.parent)
