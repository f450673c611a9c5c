"""Pairing: left and right captures within a tolerance form an epoch; a lone capture times out as incomplete."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import select

from server.context import ServerContext, now_utc
from server.db.models import Capture, Epoch
from server.db.session import transaction
from server.processing.queue import enqueue
from shared.log import get_logger

log = get_logger("server.pairing")


@dataclass(frozen=True)
class Shot:
    """A capture waiting for its partner; received_utc (when ingested) starts its timeout, else t_utc does."""

    id: int
    t_utc: datetime
    received_utc: datetime | None = None

    @property
    def waiting_since(self) -> datetime:
        """When the wait for a partner began: a backlog uploaded after an outage waits from its arrival."""
        return max(self.t_utc, self.received_utc) if self.received_utc is not None else self.t_utc


@dataclass(frozen=True)
class PairDecision:
    """One epoch to create: both shots (complete) or one (incomplete, with the reason)."""

    left: int | None
    right: int | None
    t_utc: datetime
    dt_s: float | None
    reason: str | None

    @property
    def complete(self) -> bool:
        """True when both pictures are present."""
        return self.left is not None and self.right is not None


def pair_shots(lefts: list[Shot], rights: list[Shot], tolerance_s: float, timeout_s: float,
               now: datetime) -> list[PairDecision]:
    """Join left and right shots whose times differ by at most tolerance_s, nearest first.

    A shot left without a partner becomes an incomplete epoch once it has waited timeout_s since it was
    received (a station's backlog may arrive long after capture, before its partner's); younger ones wait
    for the next call. Pure: same inputs, same decisions.
    """
    candidates = sorted(
        (abs((r.t_utc - left.t_utc).total_seconds()), left.t_utc, left.id, r.id)
        for left in lefts for r in rights
        if abs((r.t_utc - left.t_utc).total_seconds()) <= tolerance_s
    )
    used_left: set[int] = set()
    used_right: set[int] = set()
    by_id_l = {s.id: s for s in lefts}
    by_id_r = {s.id: s for s in rights}
    decisions = []
    for _, _, lid, rid in candidates:
        if lid in used_left or rid in used_right:
            continue
        used_left.add(lid)
        used_right.add(rid)
        lt, rt = by_id_l[lid].t_utc, by_id_r[rid].t_utc
        decisions.append(PairDecision(lid, rid, lt + (rt - lt) / 2, (rt - lt).total_seconds(), None))
    limit = timedelta(seconds=timeout_s)
    for shot in lefts:
        if shot.id not in used_left and now - shot.waiting_since > limit:
            decisions.append(PairDecision(shot.id, None, shot.t_utc, None,
                                          f"no right picture within {tolerance_s:g} s after {timeout_s:g} s"))
    for shot in rights:
        if shot.id not in used_right and now - shot.waiting_since > limit:
            decisions.append(PairDecision(None, shot.id, shot.t_utc, None,
                                          f"no left picture within {tolerance_s:g} s after {timeout_s:g} s"))
    return sorted(decisions, key=lambda d: d.t_utc)


def pair_pending(ctx: ServerContext, now: datetime | None = None) -> list[int]:
    """Create epochs from unpaired captures in the database and queue the complete ones; new epoch ids."""
    cfg = ctx.config.pairing
    now = now or now_utc()
    created = []
    with transaction(ctx.sessions) as session:
        rows = session.scalars(select(Capture).where(
            Capture.epoch_id.is_(None), Capture.camera_key.in_([cfg.left_camera, cfg.right_camera]))).all()
        shots = {c.id: Shot(c.id, c.captured_at_utc, c.received_at_utc) for c in rows}
        lefts = [shots[c.id] for c in rows if c.camera_key == cfg.left_camera]
        rights = [shots[c.id] for c in rows if c.camera_key == cfg.right_camera]
        by_id = {c.id: c for c in rows}
        for decision in pair_shots(lefts, rights, cfg.tolerance_s, cfg.timeout_s, now):
            epoch = Epoch(t_utc=decision.t_utc, complete=decision.complete, reason=decision.reason,
                          pair_dt_s=decision.dt_s, state="new", is_reference=False, created_at=now,
                          alerts_done=False)
            session.add(epoch)
            session.flush()
            for cid in (decision.left, decision.right):
                if cid is not None:
                    by_id[cid].epoch_id = epoch.id
            if decision.complete or ctx.config.processing.process_incomplete:
                enqueue(session, epoch, now)
            else:
                epoch.state = "incomplete"
                log.warning("incomplete_epoch", epoch=epoch.id, reason=decision.reason)
            created.append(epoch.id)
    return created
