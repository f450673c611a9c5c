"""Engines and sessions: SQLite (WAL, busy timeout, immediate write transactions) or PostgreSQL."""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import ArgumentError, NoSuchModuleError, SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from shared.errors import SlopewatchError

URL_EXAMPLES = "e.g. sqlite:////var/lib/slopewatch/slopewatch.db or postgresql+psycopg://user@host:5432/slopewatch"


class DatabaseProblem(SlopewatchError):
    """The database named by database_url cannot be used; the message is one line saying what to do."""


def shown_url(url: str | URL) -> str:
    """A database URL as it may appear in a message (password hidden)."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except ArgumentError:
        return "<not a URL>"


def first_line(exc: BaseException) -> str:
    """The first line of an error's text (drivers add SQL and links below it)."""
    text = str(getattr(exc, "orig", None) or exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def database_problem(url: str, exc: BaseException, where: str = "server.toml") -> DatabaseProblem:
    """The one-line message for an error from the database at url."""
    head = f"database_url {shown_url(url)!r} ({where})"
    if isinstance(exc, NoSuchModuleError):
        return DatabaseProblem(f"{head}: unknown database driver ({first_line(exc)}); use sqlite:/// or "
                               f"postgresql+psycopg:// ({URL_EXAMPLES})")
    if isinstance(exc, ArgumentError):
        return DatabaseProblem(f"{head}: not a database URL ({first_line(exc)}); {URL_EXAMPLES}")
    if isinstance(exc, ModuleNotFoundError):
        return DatabaseProblem(f"{head}: its driver module {exc.name!r} is not installed; install it "
                               "(pip install 'slopewatch[server]') or use postgresql+psycopg://")
    if isinstance(exc, SQLAlchemyError):
        return DatabaseProblem(f"{head}: the database cannot be used: {first_line(exc)}; check that it runs "
                               "and that the URL's host, port, user, password and database name are right")
    return DatabaseProblem(f"{head}: {type(exc).__name__}: {first_line(exc)}")


def make_engine(url: str, *, immediate: bool = True, where: str = "server.toml") -> Engine:
    """An engine for a database URL (DatabaseProblem when the URL or its driver is wrong).

    On SQLite, WAL mode and (by default) BEGIN IMMEDIATE writers: immediate transactions take SQLite's
    write lock up front, so two processes never deadlock while upgrading a read lock; readers (the API)
    pass immediate=False.
    """
    try:
        return _make_engine(url, immediate=immediate)
    except (ArgumentError, NoSuchModuleError, ModuleNotFoundError) as exc:
        raise database_problem(url, exc, where) from None


def _make_engine(url: str, *, immediate: bool) -> Engine:
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        engine = create_engine(url, connect_args={"timeout": 30.0, "check_same_thread": False},
                               pool_size=40, max_overflow=20)

        @event.listens_for(engine, "connect")
        def _on_connect(dbapi_conn: sqlite3.Connection, _record: Any) -> None:
            dbapi_conn.isolation_level = None
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=FULL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.close()

        @event.listens_for(engine, "begin")
        def _on_begin(conn: Any) -> None:
            conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")

        return engine
    return create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=30, pool_timeout=30.0)


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    """A session factory whose objects stay readable after commit."""
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def transaction(factory: sessionmaker[Session]) -> Iterator[Session]:
    """A session inside one transaction: committed on success, rolled back on error."""
    with factory() as session, session.begin():
        yield session
