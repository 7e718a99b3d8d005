"""Migration 0005 fills the hot path's counters from the rows that exist (SQLite and PostgreSQL): labels given per
participant, labels per feedback session, sessions opened per run; and the app then counts on from there."""

from __future__ import annotations

from alembic import command
from alembic.config import Config
from sqlalchemy import create_engine, text

from tests.server.conftest import ROOT


def upgrade(url: str, revision: str) -> None:
    cfg = Config(str(ROOT / "alembic.ini"))
    cfg.set_main_option("sqlalchemy.url", url)
    command.upgrade(cfg, revision)


NOW = "2026-12-01 10:00:00+00:00"


def insert_rows(url: str) -> None:
    """A study, participant 1 with two sessions of two pairs each and labels of three of the pairs (both of session
    1's, the first of session 2's), participant 2 with a run without sessions: rows as the schema of 0004 has them
    (and every later one takes)."""
    engine = create_engine(url)
    with engine.begin() as c:
        c.execute(
            text(
                "INSERT INTO studies (id, slug, title, env_id, algo, feedback_budget, queries_per_session, "
                "feedback_every, segment_length, steps, allowed_answers, consent_text, consent_version, task_text, "
                "trainer_options, created_at) VALUES (1, 's', 't', 'e', 'pebble', 10, 2, 1, 1, 1, '[\"left\"]', "
                "'c', '1', 't', '{}', :now)"
            ),
            {"now": NOW},
        )
        c.execute(text("INSERT INTO clips (sha256, size, created_at) VALUES ('c', 1, :now)"), {"now": NOW})
        for pid in (1, 2):  # participant 1: two sessions, 3 labels; participant 2: a run without sessions
            c.execute(
                text(
                    "INSERT INTO participants (id, study_id, external_id, session_nonce, created_at) "
                    "VALUES (:p, 1, :e, 'n', :now)"
                ),
                {"p": pid, "e": f"p{pid}", "now": NOW},
            )
            c.execute(
                text(
                    "INSERT INTO runs (id, study_id, participant_id, status, phase, step, feedback_used, progress, "
                    "claims, created_at, updated_at) VALUES (:p, 1, :p, 'running', 'x', 0, 0, '{}', 1, :now, :now)"
                ),
                {"p": pid, "now": NOW},
            )
        for fs, index in ((1, 0), (2, 1)):
            c.execute(
                text(
                    'INSERT INTO feedback_sessions (id, run_id, "index", step, size, status, created_at) '
                    "VALUES (:fs, 1, :i, 0, 2, 'open', :now)"
                ),
                {"fs": fs, "i": index, "now": NOW},
            )
        for q, fs, pos in ((1, 1, 0), (2, 1, 1), (3, 2, 0), (4, 2, 1)):
            c.execute(
                text(
                    "INSERT INTO query_pairs (id, session_id, run_id, position, segment0, segment1, clip0, clip1, "
                    "created_at) VALUES (:q, :fs, 1, :pos, 'a', 'b', 'c', 'c', :now)"
                ),
                {"q": q, "fs": fs, "pos": pos, "now": NOW},
            )
        for q in (1, 2, 3):
            c.execute(
                text(
                    "INSERT INTO labels (query_id, participant_id, choice, y, response_ms, created_at) "
                    "VALUES (:q, 1, 'left', 0.0, 5, :now)"
                ),
                {"q": q, "now": NOW},
            )
    engine.dispose()


def test_counters_are_backfilled_from_existing_rows(empty_url):
    upgrade(empty_url, "0004")
    insert_rows(empty_url)
    upgrade(empty_url, "0005")
    engine = create_engine(empty_url)
    with engine.connect() as c:
        given = dict(c.execute(text("SELECT id, labels_given FROM participants")).all())
        labelled = dict(c.execute(text("SELECT id, labelled FROM feedback_sessions")).all())
        sessions = dict(c.execute(text("SELECT id, session_count FROM runs")).all())
    engine.dispose()
    assert given == {1: 3, 2: 0}
    assert labelled == {1: 2, 2: 1}
    assert sessions == {1: 2, 2: 0}
    upgrade(empty_url, "head")  # and the later migrations run on top
