"""The notification decision as a pure function of observations, stored state, policy and the time.

Like Alertmanager's `needsUpdate`, nothing here reads a clock or a database: `decide()` takes the
observations of one evaluation round, the stored state of every alert key and `now`, and returns the new
states and the notices to send. Rules:

- confirm: a level counts only when the last `confirm` observations of the key were all at or above it
  (GeoMoS-style re-measurement before an alarm); the confirmed level is the lowest of those.
- first notice when a key becomes active; escalation notice when the confirmed level rises above the level
  last notified; repeat when the group's last notice is older than the repeat interval; resolved notice
  when an active key's observation clears (only when it had been notified).
- grouping: all notices of one group in one round go out as one message listing every active alert of the
  group; a new alert in an already notified group makes an 'update'.
- inhibition: while a source rule is active for a subject, target rules for that subject send nothing
  (their state still advances; they notify once the inhibition lifts, if still active).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from datetime import datetime

LEVELS = ("attention", "alert", "alarm")
RANK = {name: i for i, name in enumerate(LEVELS)}
KIND_ORDER = ("resolved", "repeat", "update", "first", "escalated")


@dataclass(frozen=True)
class Observation:
    """One rule evaluated for one subject: the level it reached now (None: below every threshold)."""

    rule: str
    subject: str
    group: str
    level: str | None
    value: float | None = None
    message: str = ""
    confirm: int = 1

    @property
    def key(self) -> str:
        """The alert key: rule and subject."""
        return f"{self.rule}/{self.subject}"


@dataclass(frozen=True)
class AlertState:
    """What is remembered about one alert key between rounds."""

    rule: str
    subject: str
    group: str
    active: bool = False
    level: str | None = None
    history: tuple[str | None, ...] = ()
    value: float | None = None
    message: str = ""
    first_seen_at: datetime | None = None
    last_change_at: datetime | None = None
    notified_at: datetime | None = None
    notified_level: str | None = None
    resolved_at: datetime | None = None

    @property
    def key(self) -> str:
        """The alert key: rule and subject."""
        return f"{self.rule}/{self.subject}"


@dataclass(frozen=True)
class Policy:
    """Notification policy."""

    repeat_interval_s: float
    send_resolved: bool = True
    inhibit: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class Notice:
    """One message to send: the group, its kind, the keys that changed and every active alert of the group."""

    group: str
    kind: str
    changes: tuple[tuple[str, str], ...]
    active: tuple[AlertState, ...]
    resolved: tuple[AlertState, ...]

    @property
    def level(self) -> str | None:
        """Highest level among the group's active alerts."""
        levels = [s.level for s in self.active if s.level is not None]
        return max(levels, key=RANK.__getitem__) if levels else None


def confirmed_level(history: tuple[str | None, ...], confirm: int) -> str | None:
    """The highest level that each of the last `confirm` observations reached, or None."""
    if confirm < 1 or len(history) < confirm:
        return None
    recent = history[-confirm:]
    if any(level is None for level in recent):
        return None
    return min((level for level in recent if level is not None), key=RANK.__getitem__)


def _advance(state: AlertState, obs: Observation, now: datetime) -> tuple[AlertState, str | None]:
    """One key's new state and its event: first|escalated|resolved|None."""
    history = (*state.history, obs.level)[-max(obs.confirm, 1):]
    state = replace(state, history=history, value=obs.value, message=obs.message, group=obs.group)
    if state.active:
        if obs.level is None:
            return replace(state, active=False, level=None, resolved_at=now, last_change_at=now), "resolved"
        level = confirmed_level(history, obs.confirm) or obs.level
        if level != state.level:
            state = replace(state, level=level, last_change_at=now)
        if state.notified_level is None:
            return state, "first"
        if RANK[level] > RANK[state.notified_level]:
            return state, "escalated"
        return state, None
    start = confirmed_level(history, obs.confirm)
    if start is None:
        return state, None
    return replace(state, active=True, level=start, first_seen_at=now, last_change_at=now, resolved_at=None,
                   notified_at=None, notified_level=None), "first"


def decide(observations: Iterable[Observation], states: Mapping[str, AlertState], policy: Policy,
           now: datetime) -> tuple[dict[str, AlertState], list[Notice]]:
    """Advance every observed key, then decide which groups get a message now."""
    new: dict[str, AlertState] = dict(states)
    events: dict[str, str] = {}
    for obs in observations:
        old = new.get(obs.key) or AlertState(rule=obs.rule, subject=obs.subject, group=obs.group)
        state, event = _advance(old, obs, now)
        new[obs.key] = state
        if event is not None:
            events[obs.key] = event

    active_sources = {(s.rule, s.subject) for s in new.values() if s.active}

    def muted(state: AlertState) -> bool:
        return any(target == state.rule and (source, state.subject) in active_sources
                   for source, target in policy.inhibit)

    notices: list[Notice] = []
    groups = sorted({s.group for s in new.values()})
    for group in groups:
        members = [s for s in new.values() if s.group == group]
        audible = [s for s in members if s.active and not muted(s)]
        changes: list[tuple[str, str]] = []
        for state in members:
            change: str | None = None
            if state.active and not muted(state):
                if state.notified_level is None:
                    change = "first"  # newly active, or active but inhibited until now
                elif state.level is not None and RANK[state.level] > RANK[state.notified_level]:
                    change = "escalated"
            elif (events.get(state.key) == "resolved" and policy.send_resolved
                  and state.notified_level is not None and not muted(state)):
                change = "resolved"
            if change is not None:
                changes.append((state.key, change))
        notified_before = any(s.notified_level is not None and s.active for s in members)
        if not changes and audible:
            last = max((s.notified_at for s in audible if s.notified_at is not None), default=None)
            if last is not None and (now - last).total_seconds() >= policy.repeat_interval_s:
                changes = [(s.key, "repeat") for s in audible]
        if not changes:
            continue
        kinds = {event for _, event in changes}
        kind = max(kinds, key=KIND_ORDER.index)
        if kind == "first" and notified_before:
            kind = "update"
        resolved = tuple(new[k] for k, e in changes if e == "resolved")
        notices.append(Notice(group=group, kind=kind, changes=tuple(sorted(changes)),
                              active=tuple(sorted(audible, key=lambda s: s.key)), resolved=resolved))
        for state in audible:
            new[state.key] = replace(state, notified_at=now, notified_level=state.level)
        for state in resolved:
            new[state.key] = replace(new[state.key], notified_level=None, notified_at=now)
    return new, notices
