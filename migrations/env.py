"""Alembic environment: the only way the schema changes. The same migrations serve SQLite and PostgreSQL."""

from __future__ import annotations

from alembic import context

from server.core.all_models import Base
from server.core.db import make_engine
from server.core.settings import Settings

config = context.config
target_metadata = Base.metadata


def run_migrations_online() -> None:
    url = config.get_main_option("sqlalchemy.url") or Settings().resolved_database_url
    if url.startswith("sqlite:///"):
        from pathlib import Path

        Path(url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
    engine = make_engine(url)
    sqlite = url.startswith("sqlite")
    with engine.connect() as connection:
        if sqlite:
            # SQLite's batch mode recreates a table to change its constraints; with foreign keys on, dropping the old
            # table would cascade to its children (runs, labels, ...). Off for the migrations, set on the driver's
            # connection before the migrations' transaction (SQLite ignores the pragma inside one), then checked.
            connection.connection.dbapi_connection.execute("PRAGMA foreign_keys=OFF")  # type: ignore[union-attr]
        context.configure(connection=connection, target_metadata=target_metadata, render_as_batch=sqlite)
        with context.begin_transaction():
            context.run_migrations()
        if sqlite:
            dbapi = connection.connection.dbapi_connection
            broken = dbapi.execute("PRAGMA foreign_key_check").fetchall()  # type: ignore[union-attr]
            dbapi.execute("PRAGMA foreign_keys=ON")  # type: ignore[union-attr]
            if broken:
                raise RuntimeError(f"the migrations left rows whose foreign keys point nowhere: {broken[:5]}")
    engine.dispose()


run_migrations_online()
