"""Database: migrations on SQLite and PostgreSQL match the models; UTC times survive a round trip."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta, timezone

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect

from server.db.migrate import current_revision, downgrade, head_revision, upgrade
from server.db.models import Base, Epoch
from server.db.session import make_engine, make_sessionmaker, transaction


def test_migrations_build_exactly_the_models(db_url: str) -> None:
    engine = make_engine(db_url)
    assert current_revision(engine) is None
    upgrade(engine)
    assert current_revision(engine) == head_revision()
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    assert diff == [], f"models and migrations differ: {diff}"
    downgrade(engine, "base")
    assert "epochs" not in inspect(engine).get_table_names()
    upgrade(engine)
    assert set(Base.metadata.tables) <= set(inspect(engine).get_table_names())
    engine.dispose()


def test_times_come_back_aware_utc(db_url: str) -> None:
    engine = make_engine(db_url)
    upgrade(engine)
    factory = make_sessionmaker(engine)
    local = datetime(2026, 5, 1, 14, 0, 0, 123000, tzinfo=timezone(timedelta(hours=2)))
    with transaction(factory) as session:
        session.add(Epoch(t_utc=local, complete=True, state="new", is_reference=False, created_at=local,
                          alerts_done=False))
    with factory() as session:
        epoch = session.query(Epoch).one()
        assert epoch.t_utc == datetime(2026, 5, 1, 12, 0, 0, 123000, tzinfo=UTC)
        assert epoch.t_utc.utcoffset() == timedelta(0)
    with pytest.raises(Exception, match="naive"), transaction(factory) as session:
        session.add(Epoch(t_utc=datetime(2026, 5, 1), complete=True, state="new", is_reference=False,
                          created_at=local, alerts_done=False))
    engine.dispose()


def test_sqlite_runs_in_wal_mode(tmp_path) -> None:  # type: ignore[no-untyped-def]
    engine = make_engine(f"sqlite:///{tmp_path / 'x.db'}")
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    engine.dispose()
