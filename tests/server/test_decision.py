"""The alert decision: table tests and a timeline with an injected clock (no database, no real time)."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import pytest

from server.alerts.decision import AlertState, Observation, Policy, confirmed_level, decide

T = datetime(2026, 5, 1, tzinfo=UTC)
POLICY = Policy(repeat_interval_s=3600.0, send_resolved=True, inhibit=(("station_offline", "no_pictures"),))


def obs(level: str | None, rule: str = "disp", subject: str = "p1", group: str = "movement",
        confirm: int = 1, value: float = 0.0) -> Observation:
    return Observation(rule=rule, subject=subject, group=group, level=level, value=value, message="m",
                       confirm=confirm)


@pytest.mark.parametrize(("history", "confirm", "expected"), [
    ((), 1, None),
    (("alert",), 1, "alert"),
    (("alert",), 2, None),
    (("attention", "alert"), 2, "attention"),
    (("alarm", "alarm"), 2, "alarm"),
    (("alarm", None), 2, None),
    ((None, "alarm", "alert", "alarm"), 3, "alert"),
    (("alarm", "alarm", "alarm"), 0, None),
])
def test_confirmed_level(history: tuple[str | None, ...], confirm: int, expected: str | None) -> None:
    assert confirmed_level(history, confirm) == expected


def _state(**kw: object) -> AlertState:
    base = {"rule": "disp", "subject": "p1", "group": "movement"}
    return AlertState(**{**base, **kw})  # type: ignore[arg-type]


# (case, stored state or None, observation, minutes since the last notice, expected kind or None, active after)
TABLE = [
    ("quiet stays quiet", None, obs(None), None, None, False),
    ("first crossing without confirm", None, obs("alert"), None, "first", True),
    ("first crossing needs confirmation", None, obs("alert", confirm=2), None, None, False),
    ("confirmed on the second epoch", _state(history=("alert",)), obs("alert", confirm=2), None, "first", True),
    ("interrupted confirmation restarts", _state(history=(None,)), obs("alert", confirm=2), None, None, False),
    ("same level inside the repeat interval", _state(active=True, level="alert", history=("alert",),
                                                     notified_level="alert"), obs("alert"), 10, None, True),
    ("same level after the repeat interval", _state(active=True, level="alert", history=("alert",),
                                                    notified_level="alert"), obs("alert"), 61, "repeat", True),
    ("escalation notifies at once", _state(active=True, level="alert", history=("alert",),
                                           notified_level="alert"), obs("alarm"), 1, "escalated", True),
    ("escalation waits for confirmation", _state(active=True, level="alert", history=("alert", "alert"),
                                                 notified_level="alert"), obs("alarm", confirm=2), 1, None, True),
    ("de-escalation is silent", _state(active=True, level="alarm", history=("alarm",),
                                       notified_level="alarm"), obs("attention"), 1, None, True),
    ("clearing sends resolved", _state(active=True, level="alert", history=("alert",),
                                       notified_level="alert"), obs(None), 1, "resolved", False),
    ("clearing an unnotified alert is silent", _state(active=True, level="alert", history=("alert",)),
     obs(None), None, None, False),
]


@pytest.mark.parametrize(("case", "state", "observation", "minutes", "kind", "active"), TABLE,
                         ids=[row[0] for row in TABLE])
def test_decision_table(case: str, state: AlertState | None, observation: Observation, minutes: int | None,
                        kind: str | None, active: bool) -> None:
    now = T + timedelta(days=1)
    states = {}
    if state is not None:
        if minutes is not None:
            state = AlertState(**{**state.__dict__, "notified_at": now - timedelta(minutes=minutes)})
        states[state.key] = state
    new, notices = decide([observation], states, POLICY, now)
    assert [n.kind for n in notices] == ([kind] if kind else []), case
    assert new[observation.key].active is active
    if kind in ("first", "escalated", "repeat"):
        assert new[observation.key].notified_at == now
        assert new[observation.key].notified_level == new[observation.key].level


def test_group_gets_one_message_and_new_members_make_an_update() -> None:
    states, notices = decide([obs("alert", subject="p1"), obs("attention", subject="p2")], {}, POLICY, T)
    assert len(notices) == 1 and notices[0].kind == "first" and len(notices[0].active) == 2
    assert notices[0].level == "alert"
    later = T + timedelta(minutes=5)
    states, notices = decide([obs("alert", subject="p1"), obs("attention", subject="p2"),
                              obs("alarm", subject="p3")], states, POLICY, later)
    assert [n.kind for n in notices] == ["update"]
    assert ("disp/p3", "first") in notices[0].changes and len(notices[0].active) == 3


def test_inhibition_mutes_then_releases() -> None:
    offline = obs("attention", rule="station_offline", subject="box-left", group="station:box-left")
    nopics = obs("attention", rule="no_pictures", subject="box-left", group="station:box-left")
    states, notices = decide([offline, nopics], {}, POLICY, T)
    assert len(notices) == 1
    assert [k for k, _ in notices[0].changes] == ["station_offline/box-left"]
    assert all(s.rule != "no_pictures" for s in notices[0].active)
    assert states["no_pictures/box-left"].active and states["no_pictures/box-left"].notified_level is None
    back = obs(None, rule="station_offline", subject="box-left", group="station:box-left")
    states, notices = decide([back, nopics], states, POLICY, T + timedelta(minutes=10))
    assert len(notices) == 1
    changes = dict(notices[0].changes)
    assert changes == {"station_offline/box-left": "resolved", "no_pictures/box-left": "first"}


def test_timeline_first_repeat_resolved_exactly_once() -> None:
    """Six hours of hourly epochs: first at the 2nd (confirm 2), repeat every 2 h, one resolved."""
    policy = Policy(repeat_interval_s=2 * 3600.0)
    levels = [None, "alert", "alert", "alert", "alert", "alert", None, None]
    states: dict[str, AlertState] = {}
    kinds = []
    for hour, level in enumerate(levels):
        states, notices = decide([obs(level, confirm=2)], states, policy, T + timedelta(hours=hour))
        kinds.append(notices[0].kind if notices else None)
    assert kinds == [None, None, "first", None, "repeat", None, "resolved", None]


def test_unobserved_keys_keep_their_state() -> None:
    states, _ = decide([obs("alert")], {}, POLICY, T)
    new, notices = decide([], states, POLICY, T + timedelta(minutes=1))
    assert new == states and notices == []
