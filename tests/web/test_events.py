"""Alert transitions as recorded in alert_events: a table of before/after states and notices."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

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


def test_engine_events_and_an_acknowledgement_on_each_backend(tmp_path: Path, db_url: str) -> None:
    """The engine's transitions and an operator's acknowledgement land in alert_events (SQLite, PostgreSQL)."""
    from server.alerts.acknowledge import acknowledge
    from server.web.fragments import alert_history, read_active_alerts
    from shared.errors import SlopewatchError
    from tests.web.sitedata import make_site

    site = make_site(tmp_path, db_url, epochs=4, shape=(40, 60))
    try:
        acknowledge(site.ctx, "lobe-displacement/zone:lobe", "operator-anna", "  on it  ")
        (active,) = read_active_alerts(site.ctx)
        assert (active.level, active.ack_by, active.ack_comment) == ("alert", "operator-anna", "on it")
        kinds = [e["kind"] for e in alert_history(site.ctx)]
        assert kinds == ["acknowledged", "escalated", "new"]
        with pytest.raises(SlopewatchError, match="nope/x"):
            acknowledge(site.ctx, "nope/x", "operator-anna", "")
    finally:
        site.ctx.close()


def test_overlay_cache_makes_each_value_once_for_concurrent_callers() -> None:
    """Eight threads asking for the same overlay at once: one make, one value."""
    import threading
    import time

    from server.web.mapview import OverlayCache

    cache = OverlayCache()
    calls: list[int] = []

    def make() -> object:
        calls.append(1)
        time.sleep(0.05)
        return object()

    got: list[object] = []
    threads = [threading.Thread(target=lambda: got.append(cache.get(("sha", "difference"), make))) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and len({id(g) for g in got}) == 1


def test_session_cookie_expires_and_refuses_a_foreign_key() -> None:
    """A cookie is good until its expiry and only under the key that signed it."""
    from server.web.session import SessionCodec

    codec = SessionCodec(b"k" * 32, max_age_s=3600.0)
    value, session = codec.issue("ab" * 32, "anna", now=1000.0)
    assert codec.verify(value, now=4599.0) == session
    assert codec.verify(value, now=4601.0) is None
    assert SessionCodec(b"j" * 32, 3600.0).verify(value, now=1001.0) is None
    assert codec.verify("garbage", now=1001.0) is None and codec.verify(None) is None
