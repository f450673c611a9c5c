"""Refusals by the data, and the one table that tells them from transient faults.

An epoch the data refuses (fog, too few inliers, poor coverage, an incomplete pair, no reference, cameras
without orientation) ends `rejected` with its reason, once; a transient fault (a worker killed, a database
outage, a full disk) is retried. `classify` is the only place that decides which is which: the queue uses it
for an epoch's state, the pipeline commands for their exit codes.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import TracebackType
from typing import Literal

from shared.errors import SlopewatchError

Verdict = Literal["rejected", "retry"]


class EpochRefused(SlopewatchError):
    """The data refuses the epoch for a reason a retry cannot change; `cause` is a short code for it."""

    def __init__(self, reason: str, cause: str = "refused") -> None:
        self.reason = reason
        self.cause = cause
        super().__init__(reason)


@dataclass(frozen=True)
class Outcome:
    """What an exception means for an epoch: rejected (with the cause) or retried."""

    verdict: Verdict
    cause: str
    reason: str


def refusal_causes() -> tuple[tuple[type[BaseException], str], ...]:
    """Pipeline errors: the stage looked at the data and said no; a retry computes the same answer.

    Imported when first needed, so that the queue's light modules (the stage contract) stay light.
    """
    from server.pipeline.icp import IcpError
    from server.pipeline.nuth_kaab import CoregistrationError
    from server.pipeline.rectify import RectifyError
    from server.pipeline.resample import GridMismatchError
    from server.pipeline.stabilise import StabiliseInputError
    from server.pipeline.stereo_surface import SurfaceInputError

    return ((StabiliseInputError, "stabilise_input"), (SurfaceInputError, "surface"), (RectifyError, "geometry"),
            (CoregistrationError, "coregistration"), (GridMismatchError, "grid"), (IcpError, "icp"))


# finer causes named by the pipeline's messages (server/pipeline/stereo_surface.py, stabilise.py)
MESSAGE_CAUSES: tuple[tuple[str, str], ...] = (
    ("no texture to match", "low_texture"),
    ("median matching precision", "low_contrast"),
    ("feature matches", "too_few_matches"),
    ("does not project into", "no_overlap"),
    ("too few inliers", "too_few_inliers"),
    ("poor coverage", "poor_coverage"),
)
# transient faults: the machine, not the data (a full disk and a lost database are OSError/DBAPIError)
TRANSIENT_CAUSES: tuple[tuple[type[BaseException], str], ...] = (
    (TimeoutError, "timeout"),
    (MemoryError, "memory"),
    (ConnectionError, "connection"),
    (OSError, "io"),
)
PIPELINE_PACKAGE = "server.pipeline"


def _raised_in_pipeline(tb: TracebackType | None) -> bool:
    """True when the innermost frame of a traceback is in a pure pipeline stage."""
    name = ""
    while tb is not None:
        name = str(tb.tb_frame.f_globals.get("__name__", ""))
        tb = tb.tb_next
    return name == PIPELINE_PACKAGE or name.startswith(PIPELINE_PACKAGE + ".")


def classify(exc: BaseException) -> Outcome:
    """Rejected (the data said no) or retry (a transient or unknown fault), with a cause and the reason.

    A plain ValueError raised by a pure stage is a refusal of its inputs (e.g. "no points to grid"); raised
    anywhere else it is taken for a fault and retried (until max_attempts marks the epoch failed).
    """
    if isinstance(exc, EpochRefused):
        return Outcome("rejected", exc.cause, exc.reason)
    for kind, cause in refusal_causes():
        if isinstance(exc, kind):
            text = str(exc)
            return Outcome("rejected", next((c for part, c in MESSAGE_CAUSES if part in text), cause), text)
    from sqlalchemy.exc import DBAPIError

    if isinstance(exc, DBAPIError):  # the database went away or refused a connection: it comes back
        return Outcome("retry", "database", f"{type(exc).__name__}: {exc}")
    for kind, cause in TRANSIENT_CAUSES:
        if isinstance(exc, kind):
            return Outcome("retry", cause, f"{type(exc).__name__}: {exc}")
    if type(exc) is ValueError and _raised_in_pipeline(exc.__traceback__):
        return Outcome("rejected", "pipeline_input", str(exc))
    return Outcome("retry", "fault", f"{type(exc).__name__}: {exc}")
