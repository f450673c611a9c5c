"""The inbox watcher: one pass over every station folder, taking only complete uploads.

A capture is complete when its picture has its final name and its sidecar `IMAGE.json` is present (the
station renames the picture first, then the sidecar). Order of effects, chosen so that kill -9 at any
point loses and doubles nothing: archive copy (idempotent) -> database row (unique per station and capture
id) -> receipt -> inbox files removed. A rerun finds the row and acknowledges the capture as a duplicate.
"""

from __future__ import annotations

import os
import re
import stat
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import DataError, IntegrityError, StatementError

from server.context import ServerContext, now_utc
from server.db.models import Capture, Quarantined, Station, Telemetry
from server.db.session import transaction
from server.ingest.imagecheck import ImageRefused, decode_check, read_header
from server.ingest.status import ProblemLog
from server.ingest.store import ArchiveMismatch, archive_file, archive_path, quarantine_files, write_receipt
from server.ingest.telemetry import (
    MAX_BYTES,
    TelemetryRefused,
    keep,
    parse_telemetry,
    record_telemetry,
)
from shared.errors import FormatError
from shared.fsutil import fsync_dir, sha256_file
from shared.log import get_logger
from shared.wire import (
    CAPTURE_ID_PATTERN,
    FILE_NAME_PATTERN,
    RECEIPT_DIR,
    SIDECAR_SUFFIX,
    TELEMETRY_DIR,
    CaptureSidecar,
    format_utc,
    load_sidecar,
    parse_json_object,
)

log = get_logger("server.ingest")
_NAME = re.compile(FILE_NAME_PATTERN)
_CAPTURE_ID = re.compile(CAPTURE_ID_PATTERN)


@dataclass
class IngestReport:
    """What one pass did; `problems` are inputs left in the inbox because of the server (retried next pass)."""

    stored: list[str] = field(default_factory=list)
    duplicates: list[str] = field(default_factory=list)
    quarantined: list[dict[str, str]] = field(default_factory=list)
    waiting: int = 0
    telemetry: int = 0
    problems: list[dict[str, str]] = field(default_factory=list)

    def as_dict(self) -> dict[str, object]:
        """JSON-ready summary."""
        return {"stored": self.stored, "duplicates": self.duplicates, "quarantined": self.quarantined,
                "waiting": self.waiting, "telemetry": self.telemetry, "problems": self.problems}


class Refused(Exception):
    """An input is refused: code for machines, reason for people, capture id and hash when known."""

    def __init__(self, code: str, reason: str, capture_id: str | None = None, sha256: str | None = None) -> None:
        super().__init__(reason)
        self.code, self.reason, self.capture_id, self.sha256 = code, reason, capture_id, sha256


_CONTENT_ERRORS = (ValueError, OverflowError, RecursionError)


def is_poison(exc: BaseException) -> bool:
    """True when an error comes from the input's content (quarantine it), not from the server (retry it).

    Values no column can hold (SQLite's int64 overflow arrives wrapped in a StatementError, PostgreSQL's as
    a DataError), undecodable text, absurd nesting. A database that is down, a full disk or a permission
    problem are the server's: the input stays and is tried again.
    """
    if isinstance(exc, DataError):
        return True
    if isinstance(exc, StatementError):
        return isinstance(exc.orig, _CONTENT_ERRORS)
    return isinstance(exc, _CONTENT_ERRORS)


def _describe(exc: BaseException) -> str:
    text = str(exc).splitlines()[0] if str(exc) else ""
    return f"{type(exc).__name__}: {text}"[:500]


class InboxWatcher:
    """Scan the inbox folders and ingest what is complete, each input on its own."""

    def __init__(self, ctx: ServerContext) -> None:
        self.ctx = ctx
        self.cfg = ctx.config.ingest
        self._problems: ProblemLog | None = None

    def run_once(self, now: datetime | None = None) -> IngestReport:
        """One pass over every station folder; one input's failure never stops another's ingest."""
        report = IngestReport()
        self._problems = ProblemLog(self.ctx.paths.data_dir, now or now_utc())
        try:
            self._scan_inbox(report, now)
        finally:
            self._problems.write(len(report.quarantined), len(report.stored))
            self._problems = None
        return report

    def _scan_inbox(self, report: IngestReport, now: datetime | None) -> None:
        inbox = self.ctx.paths.inbox
        try:
            if not inbox.is_dir():
                return
            names = sorted(os.listdir(inbox))
        except OSError as exc:
            self._problem(report, "_inbox", str(inbox), exc)
            return
        for name in names:
            path = inbox / name
            self._isolated(report, "_inbox_root", [path], self._scan_entry, report, path, name, now)

    def _scan_entry(self, report: IngestReport, path: Path, name: str, now: datetime | None) -> None:
        st = os.lstat(path)
        if not stat.S_ISDIR(st.st_mode):
            self._quarantine(report, "_inbox_root", [path], "stray_file", f"{name!r} is not a station folder", now)
            return
        folder = self.ctx.paths.station_inbox(name)
        if folder != path and not folder.is_dir():
            return
        self._scan_station(name, folder, report, now)

    def _isolated(self, report: IngestReport, station: str, paths: list[Path], action: Callable[..., object],
                  *args: Any) -> None:
        """Run action(*args) for one input; a failure is recorded for that input alone and the pass goes on."""
        try:
            action(*args)
        except Exception as exc:
            if isinstance(exc, FileNotFoundError) and not all(os.path.lexists(p) for p in paths):
                log.info("upload_vanished", station=station, files=", ".join(p.name for p in paths))
                return  # another ingest process took this upload meanwhile
            self._problem(report, station, ", ".join(p.name for p in paths), exc)

    def _problem(self, report: IngestReport, station: str, files: str, exc: BaseException) -> None:
        error = _describe(exc)
        station, files = _shown(station), _shown(files)
        report.problems.append({"station": station, "files": files, "error": error})
        if self._problems is not None:
            self._problems.add(station, files, error)

    # -- one station -------------------------------------------------------------------------------------

    def _scan_station(self, station: str, folder: Path, report: IngestReport, at: datetime | None) -> None:
        now = at or now_utc()
        self._receipts_folder(station, folder, report, at)
        files: dict[str, os.stat_result] = {}
        for name in sorted(os.listdir(folder)):
            path = folder / name
            try:
                st = os.lstat(path)
            except FileNotFoundError:
                continue
            if name == RECEIPT_DIR and stat.S_ISDIR(st.st_mode):
                continue
            if name == TELEMETRY_DIR and stat.S_ISDIR(st.st_mode):
                self._isolated(report, station, [path], self._take_telemetry, station, path, report, at)
                continue
            if not stat.S_ISREG(st.st_mode):
                self._isolated(report, station, [path], self._quarantine, report, station, [path], "not_regular",
                               f"{name!r} is not a regular file (symlink, folder or device)", at)
                continue
            if name.endswith(".part"):
                if now.timestamp() - st.st_mtime > self.cfg.stale_part_s:
                    self._isolated(report, station, [path], self._quarantine, report, station, [path],
                                   "abandoned_part",
                                   f"partial upload {name!r} untouched for over {self.cfg.stale_part_s:.0f} s", at)
                else:
                    report.waiting += 1
                continue
            if not _NAME.fullmatch(name):
                self._isolated(report, station, [path], self._quarantine, report, station, [path], "odd_name",
                               f"file name {name!r} is not allowed (letters, digits, . _ - only)", at)
                continue
            files[name] = st
        taken: set[str] = set()
        for name in sorted(files):
            image = name[: -len(SIDECAR_SUFFIX)] if name.endswith(SIDECAR_SUFFIX) else None
            if image is None or name in taken:
                continue
            if image + SIDECAR_SUFFIX != name or (image not in files and image.endswith(SIDECAR_SUFFIX)):
                continue
            if image not in files:
                taken.add(name)
                self._isolated(report, station, [folder / name], self._lone_sidecar, station, folder / name,
                               files[name], report, at)
                continue
            taken.update({image, name})
            self._isolated(report, station, [folder / image, folder / name], self._take_pair, station, folder,
                           image, name, report, at)
        for name, st in files.items():
            if name in taken:
                continue
            if now.timestamp() - st.st_mtime > self.cfg.stale_part_s:
                self._isolated(report, station, [folder / name], self._quarantine, report, station, [folder / name],
                               "no_sidecar", f"picture {name!r} without a sidecar", at)
            else:
                report.waiting += 1

    def _receipts_folder(self, station: str, folder: Path, report: IngestReport, at: datetime | None) -> None:
        """The server writes receipts/ in each inbox: a file or link the station put there goes to quarantine."""
        path = folder / RECEIPT_DIR
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            return  # write_receipt creates it when a receipt is due
        if stat.S_ISDIR(st.st_mode):
            return
        self._isolated(report, station, [path], self._quarantine, report, station, [path], "receipts_replaced",
                       f"{RECEIPT_DIR!r} must be the server's folder of receipts, the station put a "
                       f"{'symlink' if stat.S_ISLNK(st.st_mode) else 'file or device'} there", at)

    def _lone_sidecar(self, station: str, path: Path, st: os.stat_result, report: IngestReport,
                      at: datetime | None) -> None:
        now = at or now_utc()
        if self._settle_orphan_sidecar(station, path, st, report, at):
            return
        if now.timestamp() - st.st_mtime > self.cfg.stale_part_s:
            self._quarantine(report, station, [path], "sidecar_alone", f"sidecar {path.name!r} without its picture",
                             at)
        else:
            report.waiting += 1

    def _take_telemetry(self, station: str, folder: Path, report: IngestReport, at: datetime | None) -> None:
        """Record every complete telemetry document of a known station, each on its own."""
        if station not in self.ctx.stations:
            return  # its pictures are refused as unknown_station; telemetry waits for the operator
        store = self.ctx.paths.data_dir / "telemetry" / station
        for name in sorted(os.listdir(folder)):
            path = folder / name
            if name.endswith(".part") or name.startswith("."):
                continue
            self._isolated(report, station, [path], self._take_document, station, path, name, store, report, at)

    def _take_document(self, station: str, path: Path, name: str, store: Path, report: IngestReport,
                       at: datetime | None) -> None:
        st = os.lstat(path)
        try:
            if not stat.S_ISREG(st.st_mode):
                raise TelemetryRefused("not a regular file")
            if st.st_size > MAX_BYTES:
                raise TelemetryRefused(f"{st.st_size} bytes, over {MAX_BYTES}")
            fields = parse_telemetry(path.read_bytes(), station, name)
            self._plausible_time(fields["t_utc"], "telemetry document", at, TelemetryRefused)
            inserted = record_telemetry(self.ctx.sessions, station, fields)
        except TelemetryRefused as exc:
            self._quarantine(report, station, [path], exc.code, str(exc), at)
            return
        except Exception as exc:
            if not is_poison(exc):
                raise
            self._quarantine(report, station, [path], "bad_telemetry", f"could not be recorded: {_describe(exc)}",
                             at)
            return
        if inserted:
            report.telemetry += 1
        keep(path, store)

    def _plausible_time(self, t_utc: datetime, what: str, at: datetime | None,
                        error: Callable[[str, str], Exception]) -> None:
        """Refuse a time beyond now + the clock tolerance or before the site's installation date."""
        now = at or now_utc()
        latest = now + timedelta(seconds=self.cfg.clock_tolerance_s)
        if t_utc > latest:
            raise error(f"{what} is dated {format_utc(t_utc)}, after the server's time {format_utc(now)} plus the "
                        f"clock tolerance of {self.cfg.clock_tolerance_s:g} s", "time_in_future")
        installed = self.ctx.site.installed_utc
        if installed is not None and t_utc < installed:
            raise error(f"{what} is dated {format_utc(t_utc)}, before the site's installed_utc "
                        f"{format_utc(installed)}", "before_installation")

    def _take_pair(self, station: str, folder: Path, image: str, sidecar_name: str, report: IngestReport,
                   at: datetime | None) -> None:
        paths = [folder / image, folder / sidecar_name]
        try:
            sidecar, sha = self._check(station, folder, image, sidecar_name, at)
            status = self._record(station, paths[0], sidecar, sha, at)
        except Refused as exc:
            self._quarantine(report, station, paths, exc.code, exc.reason, at, exc.capture_id, exc.sha256, paths[0])
            return
        except Exception as exc:
            if not is_poison(exc):
                raise
            self._quarantine(report, station, paths, "unprocessable", f"could not be ingested: {_describe(exc)}", at,
                             _capture_id_of(paths[1]), None, paths[0])
            return
        write_receipt(folder, sidecar.capture_id, sha, at or now_utc(), status, None)
        for path in paths:
            path.unlink()
        fsync_dir(folder)
        (report.stored if status == "stored" else report.duplicates).append(sidecar.capture_id)
        log.info("ingested", station=station, capture_id=sidecar.capture_id, status=status)

    def _check(self, station: str, folder: Path, image: str, sidecar_name: str,
               at: datetime | None) -> tuple[CaptureSidecar, str]:
        """Every refusal rule, cheapest first; returns the sidecar and the verified sha256."""
        cfg = self.cfg
        side_path, image_path = folder / sidecar_name, folder / image
        side_size = os.lstat(side_path).st_size
        if side_size > cfg.max_sidecar_bytes:
            raise Refused("sidecar_too_large", f"sidecar is {side_size} bytes, over {cfg.max_sidecar_bytes}")
        raw = side_path.read_bytes()
        capture_id = _capture_id_in(raw)
        if station not in self.ctx.stations:
            raise Refused("unknown_station", f"inbox folder {station!r} is not a station of site "
                          f"{self.ctx.site.site_id!r} (known: {sorted(self.ctx.stations)})")
        try:
            sidecar = load_sidecar(raw, source=sidecar_name)
        except FormatError as exc:
            code = "newer_sidecar" if exc.field == "format_version" and "newer" in exc.problem else "bad_sidecar"
            raise Refused(code, str(exc), capture_id) from None
        cid = sidecar.capture_id
        if sidecar.station_id != station:
            raise Refused("wrong_station", f"sidecar names station {sidecar.station_id!r} but arrived in the "
                          f"inbox of {station!r}", cid)
        camera = self.ctx.stations[station][1]
        if sidecar.camera_id != camera.camera_id:
            raise Refused("unknown_camera", f"camera {sidecar.camera_id!r} is not station {station!r}'s "
                          f"camera ({camera.camera_id!r})", cid)
        if sidecar.image.file_name != image:
            raise Refused("name_mismatch", f"sidecar describes {sidecar.image.file_name!r} but sits beside "
                          f"{image!r}", cid)
        size = os.lstat(image_path).st_size
        if size > cfg.max_image_bytes:
            raise Refused("too_large", f"picture is {size} bytes, over the cap of {cfg.max_image_bytes}", cid)
        if size != sidecar.image.byte_size:
            raise Refused("size_mismatch", f"picture is {size} bytes, sidecar says {sidecar.image.byte_size} "
                          "(truncated or padded upload)", cid)
        try:
            header = read_header(image_path, sidecar.image.media_type)
        except ImageRefused as exc:
            raise Refused("bad_image", str(exc), cid) from None
        if (header.width_px, header.height_px) != (camera.width_px, camera.height_px):
            raise Refused("wrong_dimensions", f"picture header says {header.width_px}x{header.height_px} px, "
                          f"camera {self.ctx.stations[station][0]!r} is {camera.width_px}x{camera.height_px} px",
                          cid)
        if (sidecar.image.width_px, sidecar.image.height_px) != (header.width_px, header.height_px):
            raise Refused("wrong_dimensions", f"sidecar says {sidecar.image.width_px}x{sidecar.image.height_px}"
                          f" px, picture header says {header.width_px}x{header.height_px} px", cid)
        sha = sha256_file(image_path)
        if sha != sidecar.image.sha256:
            raise Refused("hash_mismatch", f"sha256 of the picture is {sha}, sidecar says {sidecar.image.sha256}",
                          cid, sha)
        try:
            decode_check(image_path, sidecar.image.media_type)
        except ImageRefused as exc:
            raise Refused("corrupt_image", str(exc), cid, sha) from None
        if cfg.require_clock_synced and not sidecar.clock.synced:
            raise Refused("clock_not_synced", "station clock was not synced when the picture was taken", cid, sha)
        if abs(sidecar.clock.offset_s) > cfg.clock_tolerance_s:
            raise Refused("clock_offset", f"station clock offset {sidecar.clock.offset_s:+.3f} s exceeds the "
                          f"tolerance of {cfg.clock_tolerance_s} s", cid, sha)
        self._plausible_time(sidecar.captured_at_utc, "picture", at,
                             lambda reason, code: Refused(code, reason, cid, sha))
        return sidecar, sha

    def _record(self, station: str, image_path: Path, sidecar: CaptureSidecar, sha: str,
                at: datetime | None) -> str:
        """Archive and insert; 'stored' or 'duplicate'; Refused when the id is taken by other bytes."""
        received = at or now_utc()
        existing = self._existing(station, sidecar.capture_id)
        if existing is not None:
            return self._duplicate_or_refuse(existing, sidecar, sha)
        target = archive_path(self.ctx.paths.archive, sha, sidecar.image.media_type)
        try:
            archive_file(image_path, target, sha)
        except ArchiveMismatch as exc:
            raise Refused("changed_during_ingest", str(exc), sidecar.capture_id) from None
        camera_key = self.ctx.stations[station][0]
        try:
            with transaction(self.ctx.sessions) as session:
                session.add(Capture(
                    station_id=station, camera_id=sidecar.camera_id, camera_key=camera_key,
                    capture_id=sidecar.capture_id, sha256=sha, captured_at_utc=sidecar.captured_at_utc,
                    received_at_utc=received, archive_path=self.ctx.paths.relative(target),
                    byte_size=sidecar.image.byte_size, width_px=sidecar.image.width_px,
                    height_px=sidecar.image.height_px, clock_offset_s=sidecar.clock.offset_s,
                    sidecar=sidecar.model_dump(mode="json")))
                s = sidecar.sensors
                session.add(Telemetry(
                    station_id=station, t_utc=sidecar.captured_at_utc, source="sidecar", battery_v=s.battery_v,
                    box_temperature_c=s.box_temperature_c, camera_temperature_c=s.camera_temperature_c,
                    humidity_pct=s.humidity_pct, clock_offset_s=sidecar.clock.offset_s))
                row = session.get(Station, station)
                if row is not None and (row.last_capture_at is None
                                        or row.last_capture_at < sidecar.captured_at_utc):
                    row.last_capture_at = sidecar.captured_at_utc
        except IntegrityError:
            existing = self._existing(station, sidecar.capture_id)
            if existing is None:
                raise
            return self._duplicate_or_refuse(existing, sidecar, sha)
        return "stored"

    def _existing(self, station: str, capture_id: str) -> str | None:
        with self.ctx.sessions() as session:
            return session.scalar(select(Capture.sha256).where(
                Capture.station_id == station, Capture.capture_id == capture_id))

    @staticmethod
    def _duplicate_or_refuse(existing_sha: str, sidecar: CaptureSidecar, sha: str) -> str:
        if existing_sha == sha:
            return "duplicate"
        raise Refused("duplicate_id", f"capture id {sidecar.capture_id} was already stored with sha256 "
                      f"{existing_sha}; this upload has {sha}", sidecar.capture_id, sha)

    def _settle_orphan_sidecar(self, station: str, path: Path, st: os.stat_result, report: IngestReport,
                               at: datetime | None) -> bool:
        """A sidecar whose picture is gone because a pass died after removing it: finish that pass."""
        if st.st_size > self.cfg.max_sidecar_bytes:
            return False
        try:
            sidecar = load_sidecar(path.read_bytes(), source=path.name)
        except (FormatError, OSError):
            return False
        existing = self._existing(station, sidecar.capture_id)
        if existing is None or existing != sidecar.image.sha256:
            return False
        write_receipt(path.parent, sidecar.capture_id, existing, at or now_utc(), "duplicate", None)
        path.unlink()
        fsync_dir(path.parent)
        report.duplicates.append(sidecar.capture_id)
        return True

    def _quarantine(self, report: IngestReport, station: str, paths: list[Path], code: str, reason: str,
                    at: datetime | None, capture_id: str | None = None, sha: str | None = None,
                    picture: Path | None = None) -> None:
        """Move an input to quarantine with its reason; a refused capture gets a receipt with the hash of the
        bytes that arrived (deploy/station/PROTOCOL.md), never the hash the station claimed."""
        when = at or now_utc()
        present = [p for p in paths if os.path.lexists(p)]
        if capture_id and sha is None and picture is not None and picture in present and picture.is_file() \
                and not picture.is_symlink():
            sha = sha256_file(picture)
        folder = quarantine_files(self.ctx.paths.quarantine, station, present, code, reason, when,
                                  {"capture_id": capture_id, "sha256": sha})
        names = _shown(", ".join(p.name for p in present))
        with transaction(self.ctx.sessions) as session:
            session.add(Quarantined(station_id=_shown(station)[:64], file_name=names[:1000], reason=reason[:4000],
                                    code=code, path=self.ctx.paths.relative(folder), at_utc=when))
        station_dir = self.ctx.paths.station_inbox(station)
        if capture_id and sha and station in self.ctx.stations and station_dir.is_dir():
            write_receipt(station_dir, capture_id, sha, when, "quarantined", f"{code}: {reason}"[:4000])
        report.quarantined.append({"files": names, "code": code, "reason": reason})
        log.warning("quarantined", station=_shown(station), code=code, reason=reason)


def _shown(name: str) -> str:
    """A file or folder name as text any database and log takes (undecodable bytes as \\xNN escapes)."""
    return name.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")


def _capture_id_in(raw: bytes) -> str | None:
    """The capture id of a sidecar we may refuse, when it is well formed (for the receipt)."""
    try:
        doc = parse_json_object(raw, "sidecar")
    except FormatError:
        return None
    cid = doc.get("capture_id")
    return cid if isinstance(cid, str) and _CAPTURE_ID.fullmatch(cid) else None


def _capture_id_of(sidecar: Path) -> str | None:
    """The capture id in a sidecar file, when it can be read and is well formed."""
    try:
        if os.lstat(sidecar).st_size > 1 << 20:
            return None
        return _capture_id_in(sidecar.read_bytes())
    except OSError:
        return None
