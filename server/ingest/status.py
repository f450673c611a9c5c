"""What the last ingest pass could not do, kept in DATA_DIR/status/ingest.json for /health and for logging once.

An input that fails for a reason that may be the server's (database down, disk full, a bug) stays in the
inbox and is listed here; the next pass tries it again. The same problem is logged only when it first
appears, and the entry keeps the time it was first seen, so an operator sees how long it has lasted.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from shared.fsutil import atomic_write_bytes
from shared.log import get_logger
from shared.wire import format_utc

log = get_logger("server.ingest")
STATUS_FORMAT_VERSION = 1


@dataclass(frozen=True)
class IngestProblem:
    """One input (or one station folder, or a whole step) that could not be handled."""

    station: str
    files: str
    error: str
    since_utc: str

    def key(self) -> tuple[str, str, str]:
        """What makes two passes' problems the same problem."""
        return self.station, self.files, self.error


def status_path(data_dir: Path) -> Path:
    """Where the status document lives."""
    return data_dir / "status" / "ingest.json"


def read_status(data_dir: Path) -> dict[str, Any] | None:
    """The last pass's status document, or None when there is none (or it is unreadable)."""
    try:
        doc = json.loads(status_path(data_dir).read_bytes())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and doc.get("format_version") == STATUS_FORMAT_VERSION else None


def ingest_health(data_dir: Path, shown: int = 20) -> dict[str, Any] | None:
    """What /health says about ingest: the last pass's time and problems (the first `shown` of them)."""
    doc = read_status(data_dir)
    if doc is None:
        return None
    problems = [{k: str(v) for k, v in p.items()} for p in doc.get("problems", []) if isinstance(p, dict)]
    return {"pass_at_utc": str(doc.get("pass_at_utc")), "problem_count": int(doc.get("problem_count", 0)),
            "problems": problems[:shown]}


def previous_problems(data_dir: Path) -> dict[tuple[str, str, str], IngestProblem]:
    """The problems the last pass listed, by key."""
    doc = read_status(data_dir) or {}
    out: dict[tuple[str, str, str], IngestProblem] = {}
    for item in doc.get("problems", []):
        try:
            problem = IngestProblem(str(item["station"]), str(item["files"]), str(item["error"]),
                                    str(item["since_utc"]))
        except (KeyError, TypeError):
            continue
        out[problem.key()] = problem
    return out


class ProblemLog:
    """Problems of one pass; each new one is logged once, a repeat of the last pass's is not."""

    def __init__(self, data_dir: Path, at: datetime) -> None:
        self.data_dir = data_dir
        self.at = at
        self.before = previous_problems(data_dir)
        self.problems: list[IngestProblem] = []

    def add(self, station: str, files: str, error: str) -> None:
        """Record a problem (and log it if the last pass did not have it)."""
        key = (station, files, error)
        old = self.before.get(key)
        if old is None:
            log.warning("ingest_problem", station=station, files=files, error=error)
        self.problems.append(old or IngestProblem(station, files, error, format_utc(self.at)))

    def write(self, quarantined: int, stored: int) -> None:
        """Replace the status document (a failure to write it is logged, never raised)."""
        resolved = [p for k, p in self.before.items() if k not in {q.key() for q in self.problems}]
        for problem in resolved:
            log.info("ingest_problem_resolved", station=problem.station, files=problem.files)
        doc = {"format_version": STATUS_FORMAT_VERSION, "pass_at_utc": format_utc(self.at),
               "problem_count": len(self.problems), "stored": stored, "quarantined": quarantined,
               "problems": [asdict(p) for p in self.problems]}
        path = status_path(self.data_dir)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(path, (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode())
        except OSError as exc:
            log.error("ingest_status_unwritable", path=str(path), error=str(exc))
