"""Migration 0007 (SQLite and PostgreSQL): every existing study gets a release salt of its own, the segments table
and the new columns exist, and the downgrade takes them away again."""

from __future__ import annotations

from alembic import command
from alembic.config import Config
from sqlalchemy import create_engine, inspect, text

from tests.server.conftest import ROOT

NOW = "2026-12-01 10:00:00+00:00"


def cfg(url: str) -> Config:
    c = Config(str(ROOT / "alembic.ini"))
    c.set_main_option("sqlalchemy.url", url)
    return c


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
    assert "render" in {col["name"] for col in insp.get_columns("feedback_sessions")}
    uniques = [u["column_names"] for u in insp.get_unique_constraints("pair_segments")]
    engine.dispose()
    assert set(salts) == {1, 2} and salts[1] != salts[2] and all(len(s) == 64 for s in salts.values())
    assert licences == {None}
    assert {"run_id", "session_id", "position", "segment0", "segment1", "length", "data", "size"} <= columns
    assert ["session_id", "position"] in uniques
    command.downgrade(cfg(empty_url), "0006")
    engine = create_engine(empty_url)
    insp = inspect(engine)
    assert not insp.has_table("pair_segments")
    assert "release_salt" not in {col["name"] for col in insp.get_columns("studies")}
    assert "render" not in {col["name"] for col in insp.get_columns("feedback_sessions")}
    engine.dispose()
    command.upgrade(cfg(empty_url), "head")
