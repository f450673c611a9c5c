"""A stand-in for the server's ingest (tests, benches): verify, archive and receipt what is in an inbox.

The real server (server/ingest) follows deploy/station/PROTOCOL.md; this keeps station tests independent.
"""

from __future__ import annotations

import os
from datetime import UTC, datetime
from pathlib import Path

from shared.fsutil import atomic_write_bytes, sha256_file
from shared.wire import RECEIPT_DIR, Receipt, ReceiptStatus, dump_receipt, load_sidecar


def process_inbox(inbox: Path, archive: Path) -> list[Receipt]:
    """Move every complete capture (sidecar present) to archive/ and write its receipt."""
    archive.mkdir(parents=True, exist_ok=True)
    (inbox / RECEIPT_DIR).mkdir(exist_ok=True)
    out = []
    for side in sorted(inbox.glob("*.json")):
        image = side.with_name(side.name[:-5])
        if not image.exists():
            continue
        sidecar = load_sidecar(side.read_bytes(), str(side))
        digest = sha256_file(image)
        status: ReceiptStatus = "stored"
        reason = None
        if digest != sidecar.image.sha256:
            status, reason = "quarantined", "sha256 mismatch"
            os.replace(image, archive / f"bad-{digest[:12]}-{image.name}")
            side.unlink()
        elif (archive / image.name).exists():
            status = "duplicate"
            image.unlink()
            side.unlink()
        else:
            os.replace(image, archive / image.name)
            os.replace(side, archive / side.name)
        receipt = Receipt(capture_id=sidecar.capture_id, sha256=digest, received_at_utc=datetime.now(UTC),
                          status=status, reason=reason)
        atomic_write_bytes(inbox / RECEIPT_DIR / f"{sidecar.capture_id}.json", dump_receipt(receipt))
        out.append(receipt)
    return out
