"""Migration 0007 (SQLite and PostgreSQL): every existing study gets a release salt of its own, the segments table
and the new columns exist, and the downgrade takes them away again."""

from __future__ import annotations

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from sqlalchemy import create_engine, inspect, text

from tests.server.conftest import ROOT

NOW = "2026-12-01 10:00:00+00:00"


def cfg(url: str) -> Config:
    c = Config(str(ROOT / "alembic.ini"))
    c.set_main_option("sqlalchemy.url", url)
    return c


def insert_row(conn, table: str, given: dict) -> int:
    """Insert a row of ``table`` with ``given`` and a plain value in every other required column; its id."""
    cols = inspect(conn).get_columns(table)
    row = dict(given)
    for col in cols:
        if col["name"] in row or col["name"] == "id" or col["nullable"] or col.get("default") is not None:
            continue
        t = col["type"]
        row[col["name"]] = (
            NOW if isinstance(t, sa.DateTime) else False if isinstance(t, sa.Boolean)
            else b"x" if isinstance(t, sa.LargeBinary) else "{}" if isinstance(t, sa.JSON)
            else 1 if isinstance(t, sa.Integer) else 0.5 if isinstance(t, sa.Float) else "x"
        )  # fmt: skip
    names = ", ".join(f'"{k}"' for k in row)  # "index" is a keyword
    values = ", ".join(f":{k}" for k in row)
    return int(conn.execute(text(f"INSERT INTO {table} ({names}) VALUES ({values}) RETURNING id"), row).scalar_one())


def test_existing_studies_get_their_own_salt_and_the_downgrade_undoes_it(empty_url):
    command.upgrade(cfg(empty_url), "0006")
    engine = create_engine(empty_url)
    with engine.begin() as c:
        for sid in (1, 2):
            c.execute(
                text(
                    "INSERT INTO studies (id, slug, title, env_id, algo, feedback_budget, queries_per_session, "
                    "feedback_every, segment_length, steps, allowed_answers, consent_text, consent_version, task_text, "
                    "trainer_options, created_at) VALUES (:id, :slug, 't', 'e', 'pebble', 10, 2, 1, 1, 1, "
                    "'[\"left\"]', 'c', '1', 't', '{}', :now)"
                ),
                {"id": sid, "slug": f"s{sid}", "now": NOW},
            )
    engine.dispose()
    command.upgrade(cfg(empty_url), "0007")
    engine = create_engine(empty_url)
    with engine.connect() as c:
        salts = dict(c.execute(text("SELECT id, release_salt FROM studies")).all())
        licences = {r[0] for r in c.execute(text("SELECT licence FROM studies"))}
    insp = inspect(engine)
    columns = {col["name"] for col in insp.get_columns("pair_segments")}
    assert {"render", "margin"} <= {col["name"] for col in insp.get_columns("feedback_sessions")}
    uniques = [u["column_names"] for u in insp.get_unique_constraints("pair_segments")]
    engine.dispose()
    assert set(salts) == {1, 2} and salts[1] != salts[2] and all(len(s) == 64 for s in salts.values())
    assert licences == {None}
    assert {"run_id", "session_id", "position", "segment0", "segment1", "length", "data", "size"} <= columns
    assert ["session_id", "position"] in uniques
    # a participant, a run, a session (with render settings and a margin) and its segments: the downgrade
    # recreates tables that other rows point at (SQLite's batch mode, foreign keys off) and must keep them whole
    engine = create_engine(empty_url)
    with engine.begin() as c:
        pid = insert_row(c, "participants", {"study_id": 1, "external_id": "PID-Mig-7"})
        run = insert_row(c, "runs", {"study_id": 1, "participant_id": pid})
        fs = insert_row(c, "feedback_sessions", {"run_id": run, "index": 0, "render": '{"fps": 25}', "margin": 2.5})
        insert_row(c, "pair_segments", {"run_id": run, "session_id": fs, "position": 0, "segment0": "a",
                                        "segment1": "b", "data": b"PK\x03\x04"})  # fmt: skip
    engine.dispose()
    command.downgrade(cfg(empty_url), "0006")
    engine = create_engine(empty_url)
    insp = inspect(engine)
    assert not insp.has_table("pair_segments")
    assert "release_salt" not in {col["name"] for col in insp.get_columns("studies")}
    fs_cols = {col["name"] for col in insp.get_columns("feedback_sessions")}
    assert "render" not in fs_cols and "margin" not in fs_cols
    with engine.connect() as c:
        assert c.execute(text("SELECT id, run_id FROM feedback_sessions")).all() == [(fs, run)]
        assert c.execute(text("SELECT id, participant_id FROM runs")).all() == [(run, pid)]
        assert c.execute(text("SELECT external_id FROM participants")).scalar_one() == "PID-Mig-7"
    engine.dispose()
    command.upgrade(cfg(empty_url), "head")
