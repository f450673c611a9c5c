"""Database problems end every server command with one line naming database_url and what to do."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared.cli import main
from tests.server.factory import site_text

COMMANDS = [["status"], ["ingest"], ["alerts", "--no-mail"], ["process"], ["reference", "show"], ["token", "list"],
            ["db-upgrade"], ["serve", "--workers", "0"]]


def _config(tmp_path: Path, url: str) -> str:
    (tmp_path / "site.toml").write_text(site_text())
    path = tmp_path / "server.toml"
    path.write_text(f'data_dir = "{tmp_path / "data"}"\nsite_file = "{tmp_path / "site.toml"}"\n'
                    f'database_url = "{url}"\nlisten_port = 1\n')
    return str(path)


def _run(args: list[str], config: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    code = main(["server", *args, "--config", config])
    _, err = capsys.readouterr()
    return code, err


@pytest.mark.parametrize(("url", "expected"), [
    ("mysqlx+nodriver://u@h/db", "unknown database driver"),
    ("this is not a url", "not a database URL"),
    ("postgresql+psycopg://postgres:hunter2@127.0.0.1:1/test?connect_timeout=2", "cannot be used"),
])
@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: c[0])
def test_bad_database_url_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], url: str, expected: str,
                                      command: list[str]) -> None:
    config = _config(tmp_path, url)
    code, err = _run(command, config, capsys)
    lines = [line for line in err.splitlines() if "database_url" in line]
    assert code == 1 and "sqlalchemy.exc" not in err, err
    assert len(lines) == 1 and expected in lines[0], err
    assert "hunter2" not in err  # the password is never printed


@pytest.mark.parametrize("command", [c for c in COMMANDS if c[0] not in ("db-upgrade", "serve")], ids=lambda c: c[0])
def test_unmigrated_schema_says_run_db_upgrade(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                               command: list[str]) -> None:
    config = _config(tmp_path, f"sqlite:///{tmp_path / 'fresh.db'}")
    code, err = _run(command, config, capsys)
    assert code == 1 and "sqlalchemy.exc" not in err
    assert "database_url" in err and "not migrated" in err and f"db-upgrade --config {config}" in err
    assert _run(["db-upgrade"], config, capsys)[0] == 0
    assert _run(["status"], config, capsys)[0] == 0


def test_a_schema_from_a_newer_version_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from sqlalchemy import create_engine, text

    url = f"sqlite:///{tmp_path / 'newer.db'}"
    config = _config(tmp_path, url)
    assert _run(["db-upgrade"], config, capsys)[0] == 0
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.execute(text("update alembic_version set version_num = '9999'"))
    engine.dispose()
    code, err = _run(["status"], config, capsys)
    assert code == 1 and "'9999'" in err and "upgrade slopewatch" in err


def test_init_with_an_unreachable_database_names_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "site.toml").write_text(site_text())
    code = main(["server", "init", "--data-dir", str(tmp_path / "srv"), "--site", str(tmp_path / "site.toml"),
                 "--database-url", "postgresql+psycopg://postgres@127.0.0.1:1/test?connect_timeout=2"])
    err = capsys.readouterr().err
    assert code == 1 and "sqlalchemy.exc" not in err
    assert "database_url 'postgresql+psycopg://postgres@127.0.0.1:1/test" in err and "cannot be used" in err
    assert str(tmp_path / "srv" / "server.toml") in err
