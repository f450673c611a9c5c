"""Alert transitions as a pure function of the states before and after a round and the notices sent.

What the alert history shows: a key became active (new), its level rose (escalated) or fell (lowered),
a reminder went out (repeated), it cleared (resolved). Like `decide()`, nothing here reads a clock or a
database; the engine records what this returns in the alert_events table.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from server.alerts.decision import RANK, AlertState, Notice

KINDS = ("new", "escalated", "lowered", "repeated", "resolved", "acknowledged")


@dataclass(frozen=True)
class Transition:
    """One change of one alert key in one round; `notice` is the index of the notice that told of it."""

    key: str
    kind: str
    state: AlertState
    notice: int | None = None


def _kind(old: AlertState | None, new: AlertState) -> str | None:
    was_active = old is not None and old.active
    if new.active and not was_active:
        return "new"
    if was_active and not new.active:
        return "resolved"
    if new.active and old is not None and old.level is not None and new.level is not None \
            and new.level != old.level:
        return "escalated" if RANK[new.level] > RANK[old.level] else "lowered"
    return None


def transitions(before: Mapping[str, AlertState], after: Mapping[str, AlertState],
                notices: Iterable[Notice]) -> list[Transition]:
    """Every key whose state changed, and every reminder, each linked to the notice that mentions it."""
    told: dict[str, int] = {}
    repeats: dict[str, int] = {}
    for i, notice in enumerate(notices):
        for key, change in notice.changes:
            if change == "repeat":
                repeats[key] = i
            else:
                told.setdefault(key, i)
    out: list[Transition] = []
    for key in sorted(after):
        state = after[key]
        kind = _kind(before.get(key), state)
        if kind is not None:
            out.append(Transition(key, kind, state, told.get(key)))
        elif key in repeats:
            out.append(Transition(key, "repeated", state, repeats[key]))
    return out
