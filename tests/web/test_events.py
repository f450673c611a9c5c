"""Alert transitions as recorded in alert_events: a table of before/after states and notices."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest

from server.alerts.decision import AlertState, Notice
from server.alerts.events import transitions

T = datetime(2026, 5, 1, tzinfo=UTC)


def state(active: bool, level: str | None) -> AlertState:
    """A state of key r/s."""
    return AlertState("r", "s", "g", active=active, level=level, first_seen_at=T)


@pytest.mark.parametrize(("before", "after", "changes", "kind", "notice"), [
    (None, state(True, "attention"), (("r/s", "first"),), "new", 0),
    (state(False, None), state(True, "alert"), (), "new", None),
    (state(True, "attention"), state(True, "alarm"), (("r/s", "escalated"),), "escalated", 0),
    (state(True, "alarm"), state(True, "alert"), (), "lowered", None),
    (state(True, "alert"), state(False, None), (("r/s", "resolved"),), "resolved", 0),
    (state(True, "alert"), state(True, "alert"), (("r/s", "repeat"),), "repeated", 0),
    (state(True, "alert"), state(True, "alert"), (), None, None),
    (None, state(False, None), (), None, None),
])
def test_transition_kinds(before: AlertState | None, after: AlertState, changes: tuple[tuple[str, str], ...],
                          kind: str | None, notice: int | None) -> None:
    """Each change of a key gives one event of the right kind, linked to the notice that told of it."""
    notices = [Notice("g", "first", changes, (after,), ())] if changes else []
    out = transitions({} if before is None else {"r/s": before}, {"r/s": after}, notices)
    if kind is None:
        assert out == []
    else:
        assert [(t.key, t.kind, t.notice) for t in out] == [("r/s", kind, notice)]
