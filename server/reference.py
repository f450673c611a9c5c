"""The reference epoch: chosen by the operator, promoted by command or API."""

from __future__ import annotations

from sqlalchemy import select, update

from server.context import ServerContext, now_utc
from server.db.models import Epoch
from server.db.session import transaction
from server.processing.queue import enqueue
from shared.errors import SlopewatchError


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
        requeued: list[int] = []
        if reprocess_later:
            later = session.scalars(select(Epoch).where(Epoch.t_utc > epoch.t_utc, Epoch.complete.is_(True))).all()
            for row in later:
                enqueue(session, row, now_utc(), fresh=True)
                requeued.append(row.id)
        return requeued


def reference_epoch(ctx: ServerContext) -> int | None:
    """The id of the reference epoch, if one was promoted."""
    with ctx.sessions() as session:
        return session.scalar(select(Epoch.id).where(Epoch.is_reference.is_(True)))
