"""The server database: models, engines and Alembic migrations."""
