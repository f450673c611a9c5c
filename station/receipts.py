"""The server's receipt for one capture: receipts/<capture_id>.json in the station's inbox (format_version 1).

{"format_version": 1, "capture_id": "...", "sha256": "<hex of the image bytes received>",
 "received_at_utc": "2026-05-01T12:00:03Z", "status": "stored" | "duplicate" | "quarantined",
 "reason": null | "text"}

The station deletes its copy only when the receipt's sha256 equals the sidecar's and status is stored or
duplicate. Documented for the server side in deploy/station/PROTOCOL.md.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Literal

RECEIPT_FORMAT_VERSION = 1
RECEIPT_DIR = "receipts"
Status = Literal["stored", "duplicate", "quarantined"]
_HEX = re.compile(r"^[0-9a-f]{64}$")


class ReceiptError(ValueError):
    """A receipt file is malformed or from a newer format."""


@dataclass(frozen=True)
class Receipt:
    """What the server says it did with one capture."""

    capture_id: str
    sha256: str
    received_at_utc: str
    status: Status
    reason: str | None = None

    def confirms(self, sha256: str) -> bool:
        """True when the server holds exactly these bytes, so the local copy may go."""
        return self.status in ("stored", "duplicate") and self.sha256 == sha256


def receipt_name(capture_id: str) -> str:
    """Path of a capture's receipt relative to the inbox."""
    return f"{RECEIPT_DIR}/{capture_id}.json"


def parse_receipt(data: bytes, source: str = "receipt") -> Receipt:
    """Parse and check a receipt; raise ReceiptError naming the field."""
    try:
        doc = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ReceiptError(f"{source}: not JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise ReceiptError(f"{source}: expected an object")
    version = doc.get("format_version")
    if not isinstance(version, int) or version < 1:
        raise ReceiptError(f"{source}: field 'format_version': expected a positive integer")
    if version > RECEIPT_FORMAT_VERSION:
        raise ReceiptError(f"{source}: format_version {version} is newer than this reader")
    for key in ("capture_id", "sha256", "received_at_utc", "status"):
        if not isinstance(doc.get(key), str):
            raise ReceiptError(f"{source}: field '{key}': expected a string")
    if not _HEX.match(doc["sha256"]):
        raise ReceiptError(f"{source}: field 'sha256': expected 64 lower-case hex digits")
    if doc["status"] not in ("stored", "duplicate", "quarantined"):
        raise ReceiptError(f"{source}: field 'status': expected stored, duplicate or quarantined")
    reason = doc.get("reason")
    if reason is not None and not isinstance(reason, str):
        raise ReceiptError(f"{source}: field 'reason': expected a string or null")
    return Receipt(doc["capture_id"], doc["sha256"], doc["received_at_utc"], doc["status"], reason)


def dump_receipt(receipt: Receipt) -> bytes:
    """Serialise a receipt (used by the test peer that plays the server)."""
    doc = {"format_version": RECEIPT_FORMAT_VERSION, "capture_id": receipt.capture_id, "sha256": receipt.sha256,
           "received_at_utc": receipt.received_at_utc, "status": receipt.status, "reason": receipt.reason}
    return (json.dumps(doc, sort_keys=True) + "\n").encode()
