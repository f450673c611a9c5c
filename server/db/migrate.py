"""Run the Alembic migrations programmatically (`slopewatch server db-upgrade`)."""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine
from sqlalchemy.exc import SQLAlchemyError

from server.db.session import DatabaseProblem, database_problem, shown_url

ALEMBIC_DIR = Path(__file__).with_name("alembic")


def alembic_config(engine: Engine) -> Config:
    """An Alembic config pointing at our migrations, bound to an engine."""
    cfg = Config()
    cfg.set_main_option("script_location", str(ALEMBIC_DIR))
    cfg.attributes["engine"] = engine
    return cfg


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Bring the schema up to a revision (head by default)."""
    command.upgrade(alembic_config(engine), revision)


def downgrade(engine: Engine, revision: str) -> None:
    """Take the schema down to a revision ('base' drops everything)."""
    command.downgrade(alembic_config(engine), revision)


def current_revision(engine: Engine) -> str | None:
    """The revision the database is at, or None when it has never been migrated."""
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def head_revision() -> str | None:
    """The newest revision this code knows."""
    return ScriptDirectory.from_config(alembic_config_no_engine()).get_current_head()


def alembic_config_no_engine() -> Config:
    """An Alembic config without an engine (for reading the script directory)."""
    cfg = Config()
    cfg.set_main_option("script_location", str(ALEMBIC_DIR))
    return cfg


def check_database(engine: Engine, where: str = "server.toml", *, need_schema: bool = True) -> None:
    """Raise DatabaseProblem (one line naming database_url) when the database is unreachable or not migrated."""
    url = engine.url.render_as_string(hide_password=False)
    try:
        current = current_revision(engine)
    except SQLAlchemyError as exc:
        raise database_problem(url, exc, where) from None
    if not need_schema:
        return
    head = head_revision()
    upgrade_hint = f"run `slopewatch server db-upgrade --config {where}`"
    if current is None:
        raise DatabaseProblem(f"database_url {shown_url(url)!r} ({where}): the schema is not migrated (no "
                              f"slopewatch tables); {upgrade_hint}")
    if current != head:
        script = ScriptDirectory.from_config(alembic_config_no_engine())
        known = {rev.revision for rev in script.walk_revisions()}
        if current not in known:
            raise DatabaseProblem(f"database_url {shown_url(url)!r} ({where}): the schema is at revision "
                                  f"{current!r}, which this slopewatch does not know (a newer version migrated "
                                  "it); upgrade slopewatch")
        raise DatabaseProblem(f"database_url {shown_url(url)!r} ({where}): the schema is at revision {current!r}, "
                              f"this slopewatch needs {head!r}; {upgrade_hint}")
