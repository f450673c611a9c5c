"""`slopewatch pipeline reference`: an operator's reference chain of one camera, kept in a JSON file.

    reference init    --file F --camera C --id ID --captured-utc T        the master reference
    reference show    --file F [--at T]                                  chain, accumulated sigma, ranking
    reference promote --file F --id ID --parent P --stabilisation S.json  S = `stabilise --json` of ID
                                                                          against P; adds ID to the chain
The file carries a format version and is written atomically; bad input leaves it unchanged.
"""

from __future__ import annotations

import argparse
import json
import math
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from server.pipeline.references import (
    ReferenceSet,
    SelectionPolicy,
    child_reference,
    master_reference,
    rank_references,
)
from shared.clitools import print_json
from shared.errors import FormatError, SlopewatchError
from shared.fsutil import atomic_write_text

NAME = "reference"
HELP = "reference images of a camera: init the master, show the chain, promote a new reference"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Command-line options."""
    parser.add_argument("action", choices=("init", "show", "promote"))
    parser.add_argument("--file", required=True, help="the camera's references JSON file")
    parser.add_argument("--camera", help="camera key (init)")
    parser.add_argument("--id", help="reference id: the epoch or capture id of its picture (init, promote)")
    parser.add_argument("--captured-utc", help="capture time of the picture, ISO 8601 UTC (init, promote)")
    parser.add_argument("--parent", help="reference the new one was stabilised against (promote)")
    parser.add_argument("--stabilisation", help="`stabilise --json` output of the new picture (promote)")
    parser.add_argument("--at", help="rank the references for a picture taken at this UTC time (show)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _time(text: str | None, what: str) -> datetime:
    if not text:
        raise SlopewatchError(f"{what} is required")
    try:
        t = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise SlopewatchError(f"{what} '{text}': expected ISO 8601, e.g. 2026-05-01T12:00:00Z") from None
    if t.tzinfo is None:
        raise SlopewatchError(f"{what} '{text}': a zone is required (UTC, ending in Z)")
    return t.astimezone(UTC)


def _load(path: Path) -> ReferenceSet:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SlopewatchError(f"{path}: no such references file (run `reference init` first)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SlopewatchError(f"{path}: not valid JSON: {exc}") from None
    try:
        return ReferenceSet.from_dict(data, str(path))
    except FormatError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise SlopewatchError(f"{path}: not a references file ({exc})") from None


def _stabilisation(path: str | None) -> tuple[np.ndarray, np.ndarray, int]:
    if not path:
        raise SlopewatchError("--stabilisation S.json is required")
    try:
        d = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SlopewatchError(f"{path}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SlopewatchError(f"{path}: not valid JSON: {exc}") from None
    if d.get("verdict") != "ok":
        raise SlopewatchError(f"{path}: the stabilisation was {d.get('verdict')!r} ({d.get('reason')}): "
                              "only an accepted one can become a reference")
    try:
        r = np.array(d["rotation"], float)
        sig = [float(d["rotation_sigma_deg"][k]) for k in ("omega", "phi", "kappa")]
        inliers = int(d["inliers"])
    except (KeyError, TypeError, ValueError):
        raise SlopewatchError(f"{path}: not a `stabilise --json` output (rotation, rotation_sigma_deg)") from None
    if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-9):
        raise SlopewatchError(f"{path}: 'rotation' is not a 3x3 rotation matrix")
    if not all(math.isfinite(s) for s in sig):
        raise SlopewatchError(f"{path}: rotation_sigma_deg has no finite values (model without covariance?)")
    return r, np.diag(np.radians(sig) ** 2), inliers


def _describe(refs: ReferenceSet) -> dict[str, Any]:
    return {"camera": refs.camera, "references": [
        {"id": r.id, "parent_id": r.parent_id, "depth": r.depth, "captured_utc": r.captured_utc.isoformat(),
         "sigma_deg": list(r.sigma_deg), "inliers_at_creation": r.inliers_at_creation} for r in refs.references]}


def run(args: argparse.Namespace) -> int:
    """Do the action; the file is replaced only when the action succeeded."""
    path = Path(args.file)
    if args.action == "init":
        if path.exists():
            raise SlopewatchError(f"{path}: exists already; references are never overwritten by init")
        if not args.camera or not args.id:
            raise SlopewatchError("init needs --camera and --id")
        refs = ReferenceSet(args.camera, (master_reference(args.id, _time(args.captured_utc, "--captured-utc")),))
        atomic_write_text(path, json.dumps(refs.to_dict(), indent=1) + "\n")
    elif args.action == "promote":
        refs = _load(path)
        if not args.id or not args.parent:
            raise SlopewatchError("promote needs --id and --parent")
        try:
            parent = refs.by_id(args.parent)
        except KeyError as exc:
            raise SlopewatchError(f"{path}: {exc.args[0]}") from None
        r, cov, inliers = _stabilisation(args.stabilisation)
        child = child_reference(parent, args.id, _time(args.captured_utc, "--captured-utc"), r, cov, inliers)
        try:
            refs = refs.with_reference(child)
        except ValueError as exc:
            raise SlopewatchError(f"{path}: {exc}") from None
        atomic_write_text(path, json.dumps(refs.to_dict(), indent=1) + "\n")
    else:
        refs = _load(path)
    out = _describe(refs)
    if args.at:
        ranked = rank_references(refs, _time(args.at, "--at"), SelectionPolicy())
        out["ranking"] = [r.id for r in ranked]
    if args.json:
        print_json(out)
    else:
        for r in out["references"]:
            sig = ", ".join(f"{s:.5f}" for s in r["sigma_deg"])
            print(f"{r['id']}: depth {r['depth']}, parent {r['parent_id']}, {r['captured_utc']}, sigma ({sig}) deg")
        if "ranking" in out:
            print("try in this order:", ", ".join(out["ranking"]))
    return 0
