"""Migration 0008 (SQLite and PostgreSQL): every existing pair's ``labelled`` flag is backfilled from the labels,
the index of unlabelled pairs is made, and GET next's read of the pending pairs uses it; downgrading removes both."""

from __future__ import annotations

from alembic import command
from alembic.config import Config
from sqlalchemy import create_engine, inspect, text

from tests.server.conftest import ROOT
from tests.server.test_migration_0005 import insert_rows, upgrade


def flags(url: str) -> dict[int, bool]:
    engine = create_engine(url)
    with engine.connect() as c:
        rows = {q: bool(f) for q, f in c.execute(text("SELECT id, labelled FROM query_pairs"))}
    engine.dispose()
    return rows


def index_names(url: str) -> set[str]:
    engine = create_engine(url)
    names = {ix["name"] for ix in inspect(engine).get_indexes("query_pairs")}
    engine.dispose()
    return names


def reloptions(url: str) -> list[str] | None:
    """PostgreSQL: the storage options set on ``query_pairs``."""
    engine = create_engine(url)
    with engine.connect() as c:
        options = c.exec_driver_sql("SELECT reloptions FROM pg_class WHERE relname = 'query_pairs'").scalar_one()
    engine.dispose()
    return options


def test_flags_are_backfilled_from_the_labels_and_the_index_is_made(empty_url):
    upgrade(empty_url, "0004")
    insert_rows(empty_url)  # pairs 1, 2 (session 1) and 3 labelled, pair 4 (session 2, position 1) not
    upgrade(empty_url, "0008")
    assert flags(empty_url) == {1: True, 2: True, 3: True, 4: False}
    assert "ix_query_pairs_unlabelled" in index_names(empty_url)
    engine = create_engine(empty_url)
    with engine.connect() as c:
        sqlite = c.dialect.name == "sqlite"
        if not sqlite:
            c.exec_driver_sql("SET enable_seqscan = off")  # four rows: a scan would be the cheaper plan
        query = "SELECT id FROM query_pairs WHERE session_id = 2 AND {} ORDER BY position LIMIT 2"
        plan = " ".join(
            str(r[-1]) for r in c.exec_driver_sql(("EXPLAIN QUERY PLAN " if sqlite else "EXPLAIN ")
                                                  + query.format("labelled = 0" if sqlite else "NOT labelled"))
        )  # fmt: skip
    engine.dispose()
    assert "ix_query_pairs_unlabelled" in plan, plan
    if not sqlite:  # the flag's UPDATE per label: vacuumed after 5% dead rows
        options = reloptions(empty_url)
        assert "autovacuum_vacuum_scale_factor=0.05" in options, options
    upgrade(empty_url, "head")
    cfg = Config(str(ROOT / "alembic.ini"))
    cfg.set_main_option("sqlalchemy.url", empty_url)
    command.downgrade(cfg, "0007")
    assert "ix_query_pairs_unlabelled" not in index_names(empty_url)
    engine = create_engine(empty_url)
    assert "labelled" not in {col["name"] for col in inspect(engine).get_columns("query_pairs")}
    engine.dispose()
    if not sqlite:
        options = reloptions(empty_url)
        assert "autovacuum_vacuum_scale_factor=0.05" not in (options or []), options  # 0005's own stay
