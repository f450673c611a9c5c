"""The demo's closing summary: what each epoch gave, next to the digital twin's exact truth."""

from __future__ import annotations

import email
import json
from dataclasses import dataclass
from datetime import UTC, datetime
from email import policy
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import select

from server.context import ServerContext
from server.db.models import Epoch, Notification
from server.processing.worker import product_dir
from shared.twin.democlock import demo_epoch


@dataclass(frozen=True)
class PointRow:
    """Measured and true displacement of one virtual point at one epoch, metres."""

    point: str
    measured_m: float
    true_m: float


@dataclass(frozen=True)
class EpochRow:
    """One epoch of the demo as the server saw it."""

    epoch_id: int
    time_utc: str
    state: str
    reason: str
    twin_epoch: int | None
    rotation_error_deg: float | None
    points: list[PointRow]


def _truth_at(scene: Any, index: int, xyz: np.ndarray) -> np.ndarray:
    """True world displacement (E, N, Up) of ground at reference points xyz since the twin's epoch 0."""
    disp = scene.displacement(index)
    if disp is None:
        return np.zeros_like(xyz)
    slope = scene.frame.to_slope(xyz)
    d = disp.sample(slope[:, 0].astype(np.float32), slope[:, 1].astype(np.float32))
    return np.asarray(scene.frame.vectors_to_world(np.asarray(d, np.float64)))


def epoch_rows(ctx: ServerContext, twin_dir: Path, zero: datetime, period_s: float) -> list[EpochRow]:
    """Every epoch with its stabilisation error and virtual-point displacements against the truth."""
    from shared.twin.api import load_twin_config
    from shared.twin.scene import scene_for

    scene = scene_for(load_twin_config(twin_dir))
    points = {vp.id: np.array([vp.x_m, vp.y_m, vp.z_m]) for vp in ctx.site.virtual_points}
    rows = []
    with ctx.sessions() as session:
        epochs = session.scalars(select(Epoch).order_by(Epoch.t_utc)).all()
        for e in epochs:
            t = e.t_utc if e.t_utc.tzinfo else e.t_utc.replace(tzinfo=UTC)
            index: int | None = demo_epoch(t, period_s, scene.config.epochs, zero)
            stages = (e.qc or {}).get("stages", {})
            rot_err = None
            stab = stages.get("stabilise", {}).get("qc", stages.get("stabilise", {}))
            if index is not None and isinstance(stab, dict):
                errs = []
                for key in ("left", "right"):
                    got = stab.get(key, {}).get("rotation_deg") if isinstance(stab.get(key), dict) else None
                    if got:
                        true = scene.epoch(index).rotation_deg[key]
                        errs += [abs(got[a] - t) for a, t in zip(("omega", "phi", "kappa"), true, strict=True)]
                rot_err = max(errs) if errs else None
            measured = json.loads((product_dir(ctx, e.id) / "change" / "report.json").read_text()) \
                if (product_dir(ctx, e.id) / "change" / "report.json").exists() else {}
            prow = []
            for vp in measured.get("virtual_points", []):
                if vp["point"] in points and index is not None:
                    true_m = float(np.linalg.norm(_truth_at(scene, index, points[vp["point"]][None])[0]))
                    got = vp.get("magnitude_m")
                    prow.append(PointRow(vp["point"], float("nan") if got is None else float(got), true_m))
            rows.append(EpochRow(e.id, e.t_utc.strftime("%Y-%m-%d %H:%M:%S"), e.state, e.reason or "", index,
                                 rot_err, prow))
    return rows


def _fmt(v: float | None, unit: str = "m", digits: int = 3) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{v:.{digits}f} {unit}"


def print_summary(out: Path, ctx: ServerContext, rows: list[EpochRow], url: str, token: str,
                  config_path: Path, outcome: str, *, serving: bool = False) -> None:
    """Print where everything is, what was measured against truth, and the alert that was mailed."""
    print("\n== slopewatch demo: what happened")
    for r in rows:
        ref = " (reference)" if r.state == "done" and not r.points and r.rotation_error_deg is None else ""
        print(f"epoch {r.epoch_id} at {r.time_utc} UTC, twin epoch {r.twin_epoch}: {r.state}{ref}"
              + (f" - {r.reason}" if r.reason else ""))
        if r.rotation_error_deg is not None:
            print(f"    box rotation recovered to {r.rotation_error_deg * 1e4:.1f} x 1e-4 deg (worst axis, both boxes)")
        moving = [p for p in r.points if p.point.startswith("lobe")]
        for p in moving:
            print(f"    {p.point}: measured {_fmt(p.measured_m)}, true {_fmt(p.true_m)}, "
                  f"error {_fmt(p.measured_m - p.true_m)}")
        stable = [p.measured_m for p in r.points if p.point.startswith("stable") and np.isfinite(p.measured_m)]
        if stable:
            print(f"    stable points: largest measured {_fmt(max(stable))}")
    print(f"\nproducts:  {ctx.paths.data_dir / 'products'}  (GeoTIFF, PNG maps, GeoJSON/CSV vectors, PLY/LAS)")
    print(f"database:  {ctx.config.database_url}")
    print(f"web page:  {url}/  (sign in with the viewer token below)")
    print(f"REST API:  {url}/api/v1/displacement/latest")
    if serving:
        print("serving:   the demo's server keeps running until Ctrl-C")
    else:
        print("serving:   the demo's server has stopped; serve its data again with")
    print(f"           slopewatch server serve --config {config_path}")
    print(f"token:     {token}   (viewer) e.g. curl -H 'Authorization: Bearer {token}' {url}/api/v1/epochs")
    mails = sorted((out / "mail").glob("*.eml"))
    with ctx.sessions() as session:
        sent = session.scalars(select(Notification).where(Notification.sent_at.is_not(None))).all()
        for n in sent:
            print(f"mail sent: {n.subject}")
    for path in mails:
        msg = email.message_from_bytes(path.read_bytes(), policy=policy.default)
        attached = [part.get_filename() or "?" for part in msg.iter_attachments()]
        print(f"mail file: {path}  to {msg['To']}: {msg['Subject']}" + (f" [attached: {', '.join(attached)}]"
                                                                         if attached else ""))
    print(f"\nresult: {outcome}")
