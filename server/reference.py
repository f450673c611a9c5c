"""The reference epoch: the first good epoch becomes it automatically; the operator may promote another."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select, update

from server.context import ServerContext, now_utc
from server.db.models import Epoch
from server.db.session import transaction
from server.processing.queue import enqueue
from shared.errors import SlopewatchError
from shared.log import get_logger

log = get_logger("server.reference")


def _mark(epoch: Epoch, how: str) -> None:
    """Record in the epoch's QC how it became the reference ("automatic" or "operator")."""
    epoch.qc = {**dict(epoch.qc or {}), "reference_chosen": how}


def promote_reference(ctx: ServerContext, epoch_id: int, *, reprocess_later: bool = False) -> list[int]:
    """Make a processed, complete epoch the reference; optionally requeue the later epochs; their ids."""
    with transaction(ctx.sessions) as session:
        epoch = session.get(Epoch, epoch_id)
        if epoch is None:
            raise SlopewatchError(f"epoch {epoch_id} does not exist")
        if not epoch.complete or epoch.state != "done":
            raise SlopewatchError(f"epoch {epoch_id} is {epoch.state} and "
                                  f"{'complete' if epoch.complete else 'incomplete'}: only a processed, "
                                  "complete epoch can be the reference")
        session.execute(update(Epoch).where(Epoch.is_reference.is_(True)).values(is_reference=False))
        epoch.is_reference = True
        _mark(epoch, "operator")
        requeued: list[int] = []
        if reprocess_later:
            later = session.scalars(select(Epoch).where(Epoch.t_utc > epoch.t_utc, Epoch.complete.is_(True))).all()
            for row in later:
                enqueue(session, row, now_utc(), fresh=True)
                requeued.append(row.id)
    log.info("reference_promoted", epoch=epoch_id, requeued=len(requeued))
    return requeued


def settle_reference(ctx: ServerContext, epoch_id: int, compared_with: Any | None) -> None:
    """After an epoch ended done: make it the reference when there is none (the first good epoch), or queue it
    again when it was processed without a reference that another worker chose meanwhile."""
    with transaction(ctx.sessions) as session:
        epoch = session.get(Epoch, epoch_id)
        if epoch is None or epoch.state != "done":
            return
        current = session.scalar(select(Epoch).where(Epoch.is_reference.is_(True)))
        if current is None:
            if epoch.complete:
                epoch.is_reference = True
                _mark(epoch, "automatic")
                log.info("reference_chosen", epoch=epoch_id, how="automatic: the first good epoch",
                         t_utc=epoch.t_utc.isoformat())
            return
        if compared_with is None and current.id != epoch_id and epoch.complete:
            enqueue(session, epoch, now_utc(), fresh=True)
            log.info("epoch_requeued", epoch=epoch_id, reason=f"processed before epoch {current.id} became the "
                     "reference")


def reference_epoch(ctx: ServerContext) -> int | None:
    """The id of the reference epoch, if there is one."""
    with ctx.sessions() as session:
        return session.scalar(select(Epoch.id).where(Epoch.is_reference.is_(True)))


def comparison_state(ctx: ServerContext) -> dict[str, Any]:
    """The reference (id, time, how chosen) and, when nothing can be compared yet, why: for `server status`."""
    with ctx.sessions() as session:
        ref = session.scalar(select(Epoch).where(Epoch.is_reference.is_(True)))
        done = session.scalars(select(Epoch).where(Epoch.state == "done", Epoch.complete.is_(True))
                               .order_by(Epoch.t_utc)).all()
        if ref is None:
            if not session.scalar(select(Epoch.id).limit(1)):
                why = "no epoch yet: waiting for the first complete pair of pictures"
            else:
                why = ("no complete epoch has been processed successfully yet; the first one becomes the "
                       "reference automatically")
            return {"reference": None, "can_compare": False, "why": why}
        later = [e for e in done if e.t_utc > ref.t_utc]
        out: dict[str, Any] = {"reference": {"epoch_id": ref.id, "t_utc": ref.t_utc.isoformat(),
                                             "chosen": dict(ref.qc or {}).get("reference_chosen", "operator")},
                               "compared_epochs": len(later), "can_compare": True}
        if not later:
            out["why"] = (f"epoch {ref.id} is the reference; nothing has been compared with it yet: waiting for "
                          "a later complete epoch")
        return out
