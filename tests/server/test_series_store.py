"""The server's series: velocity and acceleration with sigmas from the robust estimator, not epoch differences."""

from __future__ import annotations

import tomllib
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from sqlalchemy import select

from server.alerts.rules import threshold_observations
from server.db.migrate import upgrade
from server.db.models import Epoch, SeriesValue
from server.db.session import make_engine, make_sessionmaker, transaction
from server.pipeline.series import kinematics_at
from server.processing.stages import SeriesOut
from server.series_store import add_series_values
from shared.config import parse_config
from shared.config.server import AlertsSection, ThresholdRule
from shared.config.site import SiteConfig
from tests.server.factory import site_text

T0 = datetime(2026, 5, 1, 10, tzinfo=UTC)


def test_stored_velocity_is_the_robust_estimate_with_sigma(db_url: str) -> None:
    engine = make_engine(db_url)
    upgrade(engine)
    sessions = make_sessionmaker(engine)
    rng = np.random.default_rng(23)
    days = np.array([d for d in np.arange(0.0, 80.0, 2.0) if not 30.0 <= d < 42.0])  # a 12-day fog gap
    truth = 0.006 * days + 0.00004 * days**2  # accelerating, metres
    obs = truth + rng.normal(0, 0.02, days.size)
    obs[20] += 0.40  # a gross error (seed 002 sect. 5)
    for i, (d, value) in enumerate(zip(days, obs, strict=True)):
        t = T0 + timedelta(days=float(d))
        with transaction(sessions) as session:
            epoch = Epoch(t_utc=t, complete=True, state="done", is_reference=i == 0, created_at=t, alerts_done=False)
            session.add(epoch)
            session.flush()
            add_series_values(session, epoch.id, t, [SeriesOut("p1", float(value), zone="lobe")])
            if i == 1:
                first = session.scalars(select(SeriesValue).order_by(SeriesValue.t_utc)).all()
                assert first[1].velocity_m_per_day is None and "2 point(s)" in str(first[1].kinematics_note)
    with sessions() as session:
        rows = session.scalars(select(SeriesValue).order_by(SeriesValue.t_utc)).all()
    assert len(rows) == days.size
    vel = np.array([np.nan if r.velocity_m_per_day is None else r.velocity_m_per_day for r in rows])
    sig = np.array([np.nan if r.velocity_sigma_m_per_day is None else r.velocity_sigma_m_per_day for r in rows])
    for k in (5, 20, -1):  # what the estimator gives on the whole series (earlier epochs refined by later ones)
        expected = kinematics_at(days, obs, float(days[k]))
        assert vel[k] == pytest.approx(expected.velocity_m_per_day, rel=1e-9)
        assert sig[k] == pytest.approx(expected.velocity_sigma_m_per_day, rel=1e-9)
    newest = rows[-1]
    assert newest.acceleration_m_per_day2 is not None and newest.acceleration_sigma_m_per_day2 is not None
    assert newest.acceleration_m_per_day2 == pytest.approx(0.00008, abs=3 * newest.acceleration_sigma_m_per_day2)
    true_v = 0.006 + 0.00008 * days
    backward = np.diff(obs) / np.diff(days)  # what was stored before
    rms = float(np.sqrt(np.nanmean((vel - true_v) ** 2)))
    assert rms < 0.25 * float(np.sqrt(np.mean((backward - true_v[1:]) ** 2)))
    assert np.nanmean(np.abs(vel - true_v) <= 1.96 * sig) > 0.8
    rule = ThresholdRule(name="p1_speed", quantity="velocity", point="p1", attention=0.001, alarm=1.0)
    site = parse_config(tomllib.loads(site_text()), SiteConfig, "site.toml")
    with sessions() as session:
        (obs_v,) = threshold_observations(session, AlertsSection(rules=[rule]), site, newest.epoch_id)
    assert obs_v.value == pytest.approx(newest.velocity_m_per_day) and obs_v.level == "attention"
    assert f"± {newest.velocity_sigma_m_per_day:.4f} m/day" in obs_v.message
    v, s = abs(newest.velocity_m_per_day or 0.0), newest.velocity_sigma_m_per_day or 0.0
    plain = ThresholdRule(name="p1_just", quantity="velocity", point="p1", attention=v - 0.5 * s)
    sure = plain.model_copy(update={"min_sigmas": 1.0})  # 0.5 sigma over the limit is not 1 sigma over it
    with sessions() as session:
        (o_plain,) = threshold_observations(session, AlertsSection(rules=[plain]), site, newest.epoch_id)
        (o_sure,) = threshold_observations(session, AlertsSection(rules=[sure]), site, newest.epoch_id)
    assert o_plain.level == "attention" and o_sure.level is None
    engine.dispose()


@pytest.mark.postgres
def test_two_workers_writing_one_points_series_at_once_wait_for_each_other(pg_url: str) -> None:
    """A reprocessed epoch replaces its value while a live epoch re-estimates the same window (issue #27)."""
    import threading
    import time

    engine = make_engine(pg_url)
    upgrade(engine)
    sessions = make_sessionmaker(engine)
    ids = []
    for i in range(6):
        t = T0 + timedelta(hours=6 * i)
        with transaction(sessions) as session:
            epoch = Epoch(t_utc=t, complete=True, state="done", is_reference=i == 0, created_at=t, alerts_done=True)
            session.add(epoch)
            session.flush()
            ids.append((epoch.id, t))
    for epoch_id, t in ids[:5]:
        with transaction(sessions) as session:
            add_series_values(session, epoch_id, t, [SeriesOut("p1", 0.01 * epoch_id, "lobe")])
    replaced, errors = threading.Event(), []

    def reprocess() -> None:  # epoch 3 again: its row is deleted and written anew, held 0.5 s before commit
        with transaction(sessions) as session:
            add_series_values(session, ids[2][0], ids[2][1], [SeriesOut("p1", 0.5, "lobe")])
            replaced.set()
            time.sleep(0.5)

    def live() -> None:  # the newest epoch re-estimates every row in its window, epoch 3's among them
        replaced.wait(10)
        try:
            with transaction(sessions) as session:
                add_series_values(session, ids[5][0], ids[5][1], [SeriesOut("p1", 0.06, "lobe")])
        except Exception as exc:  # StaleDataError without the lock: the row it updates was deleted meanwhile
            errors.append(exc)

    threads = [threading.Thread(target=reprocess), threading.Thread(target=live)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(30)
    assert not errors, errors
    with transaction(sessions) as session:
        rows = session.scalars(select(SeriesValue).order_by(SeriesValue.t_utc)).all()
        assert [round(r.displacement_m, 6) for r in rows] == [0.01, 0.02, 0.5, 0.04, 0.05, 0.06]
        days = np.array([(r.t_utc - rows[0].t_utc).total_seconds() / 86400.0 for r in rows])
        y = np.array([r.displacement_m for r in rows])
        for r, d in zip(rows, days, strict=True):  # every estimate saw every value: as if written one by one
            est = kinematics_at(days, y, float(d), None)
            assert r.velocity_m_per_day == pytest.approx(est.velocity_m_per_day, nan_ok=True)
    engine.dispose()
