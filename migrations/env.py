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
        dbapi = connection.connection.dbapi_connection
        if sqlite:
            # SQLite's batch mode recreates a table to change its constraints; with foreign keys on, dropping the old
            # table would cascade to its children (runs, labels, ...). Off for the migrations, set on the driver's
            # connection before the migrations' transaction (SQLite ignores the pragma inside one), checked inside
            # that transaction (a violation rolls every migration of this upgrade back), and on again in any case.
            dbapi.execute("PRAGMA foreign_keys=OFF")  # type: ignore[union-attr]
        try:
            # SQLite too runs the whole upgrade in one transaction (its DDL is transactional: the engine emits BEGIN)
            context.configure(
                connection=connection,
                target_metadata=target_metadata,
                render_as_batch=sqlite,
                transactional_ddl=True,
            )
            with context.begin_transaction():
                context.run_migrations()
                if sqlite:
                    broken = connection.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
                    if broken:
                        rows = [tuple(r) for r in broken[:5]]
                        raise RuntimeError(f"the migrations left rows whose foreign keys point nowhere: {rows}")
        finally:
            if sqlite:
                if connection.in_transaction():
                    connection.rollback()
                dbapi.execute("PRAGMA foreign_keys=ON")  # type: ignore[union-attr]
    engine.dispose()


run_migrations_online()
