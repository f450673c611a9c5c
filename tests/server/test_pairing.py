"""Pairing by time: nearest partner within the tolerance; lone pictures time out as incomplete epochs."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from sqlalchemy import select

from server.db.models import Epoch, Job
from server.ingest.watcher import InboxWatcher
from server.pairing import Shot, pair_pending, pair_shots
from tests.server.factory import STATIONS, T0, make_server, upload

T = datetime(2026, 5, 1, tzinfo=UTC)


def s(i: int, seconds: float) -> Shot:
    return Shot(i, T + timedelta(seconds=seconds))


NOW_LATE = T + timedelta(hours=1)
NOW_EARLY = T + timedelta(seconds=30)


@pytest.mark.parametrize(("lefts", "rights", "now", "expected"), [
    ([s(1, 0)], [s(2, 0.5)], NOW_EARLY, [(1, 2)]),
    ([s(1, 0)], [s(2, 2.0)], NOW_EARLY, [(1, 2)]),
    ([s(1, 0)], [s(2, 2.1)], NOW_EARLY, []),
    ([s(1, 0)], [s(2, 2.1)], NOW_LATE, [(1, None), (None, 2)]),
    ([s(1, 0), s(3, 1.5)], [s(2, 1.4)], NOW_EARLY, [(3, 2)]),
    ([s(1, 0), s(3, 1.5)], [s(2, 1.4)], NOW_LATE, [(1, None), (3, 2)]),
    ([s(1, 0), s(3, 3600 * 0.25)], [s(2, -1.0), s(4, 3600 * 0.25 + 1)], NOW_LATE, [(1, 2), (3, 4)]),
    ([], [s(2, 0)], NOW_LATE, [(None, 2)]),
    ([], [], NOW_LATE, []),
])
def test_pair_shots(lefts: list[Shot], rights: list[Shot], now: datetime,
                    expected: list[tuple[int | None, int | None]]) -> None:
    decisions = pair_shots(lefts, rights, tolerance_s=2.0, timeout_s=600.0, now=now)
    assert sorted(((d.left, d.right) for d in decisions), key=str) == sorted(expected, key=str)
    for d in decisions:
        assert d.complete == (d.left is not None and d.right is not None)
        assert (d.reason is None) == d.complete


def test_lone_capture_becomes_incomplete_epoch_not_queued(tmp_path: Path) -> None:
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}")
    upload(ctx, STATIONS["left"], T0, 0)
    InboxWatcher(ctx).run_once(T0)
    assert pair_pending(ctx, T0 + timedelta(seconds=60)) == []
    [epoch_id] = pair_pending(ctx, T0 + timedelta(seconds=601))
    with ctx.sessions() as session:
        epoch = session.get(Epoch, epoch_id)
        assert epoch is not None and not epoch.complete and epoch.state == "incomplete"
        assert "no right picture" in (epoch.reason or "")
        assert session.scalars(select(Job)).all() == []
    ctx.close()


def test_timeout_runs_from_arrival_so_a_backlog_still_pairs(tmp_path: Path) -> None:
    """After an outage the left backlog arrives days late, before the right one: it waits for its partners."""
    ctx = make_server(tmp_path, f"sqlite:///{tmp_path / 's.db'}")
    arrival = T0 + timedelta(days=3)
    for i in range(3):
        upload(ctx, STATIONS["left"], T0 + timedelta(hours=i), i)
    InboxWatcher(ctx).run_once(arrival)
    assert pair_pending(ctx, arrival + timedelta(seconds=30)) == []
    for i in range(2):
        upload(ctx, STATIONS["right"], T0 + timedelta(hours=i, seconds=0.4), i)
    InboxWatcher(ctx).run_once(arrival + timedelta(seconds=300))
    assert len(pair_pending(ctx, arrival + timedelta(seconds=301))) == 2
    assert pair_pending(ctx, arrival + timedelta(seconds=599)) == []
    [lone] = pair_pending(ctx, arrival + timedelta(seconds=601))
    with ctx.sessions() as session:
        epochs = {e.id: e for e in session.scalars(select(Epoch)).all()}
    assert sum(e.complete for e in epochs.values()) == 2
    assert not epochs[lone].complete and epochs[lone].t_utc == T0 + timedelta(hours=2)
    assert epochs[lone].state == "incomplete"
    ctx.close()


def test_waiting_since_is_the_later_of_capture_and_arrival() -> None:
    late = Shot(1, T, T + timedelta(days=1))
    assert late.waiting_since == T + timedelta(days=1)
    assert Shot(2, T, T - timedelta(seconds=5)).waiting_since == T  # station clock a little ahead
    assert pair_shots([late], [], 2.0, 600.0, T + timedelta(days=1, seconds=599)) == []
    assert len(pair_shots([late], [], 2.0, 600.0, T + timedelta(days=1, seconds=601))) == 1
