"""When stabilisation inliers against the reference epoch decay, propose a newer epoch for the operator to promote.

Issue 4 / seed 002 sect. 3.2: appearance drifts with seasons and light, so inliers against a fixed reference
decay. The server knows no "inliers at creation" for a promoted epoch, so its baseline is the median inlier
count of the first `recent_epochs` epochs stabilised against it. Per camera: a proposal is due when the median
of the last `recent_epochs` falls below `decay_fraction` x baseline or below `min_inliers` (thresholds of
server.pipeline.references.SelectionPolicy). Candidate: the latest processed, complete epoch stabilised for
every camera. Only epochs whose done stabilise run recorded `reference_epoch_id` equal to the current
reference count (runs from before that was recorded are ignored). The operator accepts with
`slopewatch server reference promote --epoch N`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from statistics import median

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.context import ServerContext
from server.db.models import Epoch, Stabilisation, StageRun
from server.pipeline.references import SelectionPolicy

STABILISE_STAGE = "stabilise"
REFERENCE_KEY = "reference_epoch_id"


@dataclass(frozen=True)
class EpochInliers:
    """One epoch stabilised against the reference: its time, inliers per camera, whether it can be promoted."""

    epoch_id: int
    t_utc: datetime
    inliers: Mapping[str, int]
    promotable: bool


@dataclass(frozen=True)
class ReferenceDecision:
    """The proposed epoch (None: no proposal) and why, with the numbers."""

    epoch_id: int | None
    reason: str


def decide_reference(reference_epoch_id: int | None, cameras: Sequence[str], history: Sequence[EpochInliers],
                     policy: SelectionPolicy | None = None) -> ReferenceDecision:
    """Propose the latest promotable epoch when any camera's recent median inliers decayed from its baseline."""
    p = policy or SelectionPolicy()
    n = p.recent_epochs
    if reference_epoch_id is None:
        return ReferenceDecision(None, "no proposal: no reference epoch has been promoted")
    full = sorted((h for h in history if all(c in h.inliers for c in cameras)), key=lambda h: (h.t_utc, h.epoch_id))
    if len(full) < n:
        return ReferenceDecision(None, f"no proposal: {len(full)} epoch(s) stabilised against reference "
                                       f"{reference_epoch_id} for every camera, {n} needed")
    triggers, holds = [], []
    for cam in cameras:
        baseline = median(h.inliers[cam] for h in full[:n])
        recent = median(h.inliers[cam] for h in full[-n:])
        numbers = (f"camera '{cam}': median inliers {recent:g} over the last {n} epochs vs baseline {baseline:g} "
                   f"(first {n} epochs against reference {reference_epoch_id})")
        if recent < p.min_inliers:
            triggers.append(f"{numbers} < min_inliers {p.min_inliers}")
        elif recent < p.decay_fraction * baseline:
            triggers.append(f"{numbers} < {p.decay_fraction:g} x baseline = {p.decay_fraction * baseline:g}")
        else:
            holds.append(numbers)
    if not triggers:
        return ReferenceDecision(None, "no proposal: inliers hold; " + "; ".join(holds))
    candidates = [h for h in full if h.promotable]
    if not candidates:
        return ReferenceDecision(None, "no proposal: no processed, complete epoch to promote; " + "; ".join(triggers))
    latest = candidates[-1]
    if latest.epoch_id == reference_epoch_id:
        return ReferenceDecision(None, f"no proposal: the candidate epoch {latest.epoch_id} is already the reference")
    return ReferenceDecision(latest.epoch_id, f"epoch {latest.epoch_id}: " + "; ".join(triggers))


def load_history(session: Session, reference_epoch_id: int) -> list[EpochInliers]:
    """Epochs whose latest done stabilise run was against the reference, with their stabilisation inliers."""
    runs = session.scalars(select(StageRun).where(StageRun.stage == STABILISE_STAGE, StageRun.status == "done")
                           .order_by(StageRun.id)).all()
    latest_ref = {r.epoch_id: (r.qc or {}).get(REFERENCE_KEY) for r in runs}
    ids = [e for e, ref in latest_ref.items() if ref == reference_epoch_id]
    if not ids:
        return []
    rows = session.execute(select(Stabilisation, Epoch).join(Epoch, Epoch.id == Stabilisation.epoch_id)
                           .where(Stabilisation.epoch_id.in_(ids))).all()
    inliers: dict[int, dict[str, int]] = {}
    epochs: dict[int, Epoch] = {}
    for stab, epoch in rows:
        inliers.setdefault(epoch.id, {})[stab.camera_key] = stab.inliers
        epochs[epoch.id] = epoch
    return [EpochInliers(i, e.t_utc, inliers[i], e.complete and e.state == "done") for i, e in epochs.items()]


def reference_proposal(ctx: ServerContext, policy: SelectionPolicy | None = None) -> ReferenceDecision:
    """The proposal for the server's current reference epoch, from the database."""
    with ctx.sessions() as session:
        ref = session.scalar(select(Epoch.id).where(Epoch.is_reference.is_(True)))
        history = load_history(session, ref) if ref is not None else []
    return decide_reference(ref, sorted(ctx.site.cameras), history, policy)
