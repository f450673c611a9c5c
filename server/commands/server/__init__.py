"""`slopewatch server`: run and operate the control-centre server (one module per command)."""

from __future__ import annotations

from collections.abc import Sequence

from shared.clitools import run_commands


def main(argv: Sequence[str], prog: str = "slopewatch server") -> int:
    """Run one server command; a database failure midway becomes one line naming database_url."""
    from sqlalchemy.exc import SQLAlchemyError

    from server.db.session import DatabaseProblem, first_line

    try:
        return run_commands(__name__, __doc__ or "", argv, prog)
    except SQLAlchemyError as exc:
        raise DatabaseProblem(f"database error: {first_line(exc)}; check database_url in the server.toml given "
                              "by --config, that the database runs and that `slopewatch server db-upgrade` "
                              "was run") from None
