"""Where ingest puts things: the content-addressed archive, quarantine folders and receipts."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import stat
from datetime import datetime
from pathlib import Path

from shared.fsutil import atomic_write_bytes, fsync_dir, move_path
from shared.wire import RECEIPT_DIR, Receipt, compact_utc, dump_receipt, format_utc

QUARANTINE_FORMAT_VERSION = 1
_SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]")


def archive_path(archive_dir: Path, sha256: str, media_type: str) -> Path:
    """Content address of a picture: archive/ab/cd/<sha256>.<ext>."""
    ext = {"image/jpeg": "jpg", "image/png": "png"}.get(media_type, "bin")
    return archive_dir / sha256[:2] / sha256[2:4] / f"{sha256}.{ext}"


class ArchiveMismatch(ValueError):
    """The bytes copied into the archive are not the bytes that were checked (the file changed meanwhile)."""


def archive_file(source: Path, target: Path, sha256: str | None = None) -> None:
    """Copy a picture into the archive (temp, fsync, rename); a present target is left as it is.

    With sha256, the copy is hashed as it is written and refused (ArchiveMismatch, nothing archived) when it
    differs: a station may still write to a picture after its sidecar arrived.
    """
    if target.exists():
        return
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
    digest = hashlib.sha256()
    try:
        with open(source, "rb") as src, open(tmp, "wb") as dst:
            while chunk := src.read(1 << 20):
                digest.update(chunk)
                dst.write(chunk)
            dst.flush()
            os.fsync(dst.fileno())
        if sha256 is not None and digest.hexdigest() != sha256:
            raise ArchiveMismatch(f"the picture changed while it was archived: sha256 {digest.hexdigest()} now, "
                                  f"{sha256} when checked")
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, target)
    fsync_dir(target.parent)


def write_receipt(inbox: Path, capture_id: str, sha256: str, received_at: datetime, status: str,
                  reason: str | None) -> Path:
    """Write receipts/<capture_id>.json atomically into a station's inbox (shared/wire.py Receipt)."""
    receipt = Receipt.model_validate({"capture_id": capture_id, "sha256": sha256, "received_at_utc": received_at,
                                      "status": status, "reason": reason})
    folder = inbox / RECEIPT_DIR
    try:
        folder.mkdir()
    except FileExistsError:
        if not stat.S_ISDIR(os.lstat(folder).st_mode):  # never write through a link or over a station's file
            raise NotADirectoryError(errno.ENOTDIR, f"{folder} is not a folder: receipts cannot be written") from None
    path = folder / f"{receipt.capture_id}.json"
    atomic_write_bytes(path, dump_receipt(receipt))
    return path


def safe_component(name: str) -> str:
    """A file-name-safe rendering of a name a client sent (for quarantine folders only)."""
    cleaned = _SAFE_NAME.sub("_", name).lstrip(".")[:80]
    return cleaned or "unnamed"


def quarantine_files(quarantine_dir: Path, station_dir_name: str, files: list[Path], code: str, reason: str,
                     at: datetime, extra: dict[str, object] | None = None) -> Path:
    """Move refused files (never delete) into quarantine/<station>/<time>-<code>-<n>/ with reason.json.

    The inbox may sit on another filesystem (shared/fsutil.py move_path copies, fsyncs, renames, unlinks).
    """
    base = quarantine_dir / safe_component(station_dir_name)
    base.mkdir(parents=True, exist_ok=True)
    stem = f"{compact_utc(at)}-{code}"
    n = 0
    while True:
        folder = base / f"{stem}-{n:03d}"
        try:
            folder.mkdir()
            break
        except FileExistsError:
            n += 1
    moves = [(path, folder / f"{i:02d}-{safe_component(path.name)}") for i, path in enumerate(files)]
    doc = {"format_version": QUARANTINE_FORMAT_VERSION, "code": code, "reason": reason,
           "station_folder": station_dir_name, "at_utc": format_utc(at),
           "files": [{"original_name": src.name, "stored_as": dst.name} for src, dst in moves], **(extra or {})}
    atomic_write_bytes(folder / "reason.json", (json.dumps(doc, indent=2, sort_keys=True) + "\n").encode())
    moved = 0
    try:
        for src, dst in moves:
            move_path(src, dst)
            moved += 1
    except BaseException:
        if moved == 0:  # nothing of the input is here: leave no empty quarantine folder behind
            (folder / "reason.json").unlink(missing_ok=True)
            folder.rmdir()
        raise
    fsync_dir(folder)
    fsync_dir(base)
    if files:
        fsync_dir(files[0].parent)
    return folder
