"""Migration 0006 (the study design) on a database holding a study's data: nothing is lost (on SQLite a changed
constraint recreates the table, which with foreign keys on would cascade to its children: migrations/env.py turns
them off for the migrations and checks them after), existing rows get the defaults, and downgrade then upgrade
again keeps every row. SQLite and PostgreSQL."""

from __future__ import annotations

import pytest
from alembic import command
from alembic.config import Config
from sqlalchemy import create_engine, text
from sqlalchemy.exc import IntegrityError

from tests.server.conftest import ROOT

TABLES = ("studies", "participants", "runs", "feedback_sessions", "query_pairs", "labels")
T = "2026-01-01 00:00:00+00:00"


def counts(engine) -> dict[str, int]:
    with engine.connect() as c:
        return {t: c.execute(text(f"SELECT count(*) FROM {t}")).scalar_one() for t in TABLES}


def test_0006_keeps_every_row_and_gives_old_rows_the_defaults(empty_url):
    cfg = Config(str(ROOT / "alembic.ini"))
    cfg.set_main_option("sqlalchemy.url", empty_url)
    command.upgrade(cfg, "0005")
    engine = create_engine(empty_url)
    sha = "a" * 64
    with engine.begin() as c:
        for sql in (
            "INSERT INTO studies (id, slug, title, env_id, algo, feedback_budget, queries_per_session, feedback_every,"
            " segment_length, steps, allowed_answers, consent_text, consent_version, task_text, trainer_options,"
            " require_signed_links, max_pending_runs, inactive_after_s, created_at) VALUES (1, 's', 't',"
            " 'metaworld/window-open', 'adloss', 4, 2, 500, 10, 2000, '[\"left\", \"right\"]', 'c', '1', 't', '{}',"
            f" false, 50, 1800, '{T}')",
            "INSERT INTO participants (id, study_id, external_id, session_nonce, created_at, consent_at,"
            f" consent_version) VALUES (1, 1, 'a', 'n', '{T}', '{T}', '1')",
            "INSERT INTO runs (id, study_id, participant_id, status, phase, step, feedback_used, progress, claims,"
            f" created_at, updated_at) VALUES (1, 1, 1, 'running', 'training', 0, 0, '{{}}', 1, '{T}', '{T}')",
            'INSERT INTO feedback_sessions (id, run_id, "index", step, size, status, created_at)'
            f" VALUES (1, 1, 0, 100, 2, 'open', '{T}')",
            f"INSERT INTO clips (sha256, size, created_at) VALUES ('{sha}', 1, '{T}')",
            "INSERT INTO query_pairs (id, session_id, run_id, position, segment0, segment1, clip0, clip1, created_at)"
            f" VALUES (1, 1, 1, 0, 'x', 'y', '{sha}', '{sha}', '{T}')",
            "INSERT INTO labels (id, query_id, participant_id, choice, y, response_ms, created_at)"
            f" VALUES (1, 1, 1, 'left', 0.0, 5, '{T}')",
        ):
            c.execute(text(sql))
    before = counts(engine)
    assert before == dict.fromkeys(TABLES, 1)
    command.upgrade(cfg, "head")
    assert counts(engine) == before
    with engine.connect() as c:
        assert c.execute(text("SELECT arm, sequence FROM runs")).one() == (None, 0)
        assert c.execute(text("SELECT swapped FROM query_pairs")).scalar_one() in (False, 0)
        study = c.execute(text("SELECT assignment, randomise_placement, definition_version FROM studies")).one()
        assert (study[0], bool(study[1]), study[2]) == ("blocked", False, 1)
        assert c.execute(text("SELECT definition_hash FROM labels")).scalar_one() is None
        # a second run of the same participant (a within-subject study's next arm) is allowed now
        c.execute(
            text(
                "INSERT INTO runs (id, study_id, participant_id, status, phase, step, feedback_used, progress, claims,"
                f" created_at, updated_at, sequence) VALUES (2, 1, 1, 'pending', 'queued', 0, 0, '{{}}', 0, '{T}',"
                f" '{T}', 1)"
            )
        )
        c.execute(text("DELETE FROM runs WHERE id = 2"))  # (before 0006 a participant has one run)
        c.commit()
    command.downgrade(cfg, "0005")
    assert counts(engine) == before
    command.upgrade(cfg, "head")
    assert counts(engine) == before
    engine.dispose()


def test_0006_keeps_the_unique_participant_per_study_and_sqlite_pairs_count_on(empty_url):
    """The rebuilt tables keep their constraints: one participant per (study, external id); on SQLite query_pairs
    is AUTOINCREMENT after 0006 (control pairs take ids of its space from its counter)."""
    cfg = Config(str(ROOT / "alembic.ini"))
    cfg.set_main_option("sqlalchemy.url", empty_url)
    command.upgrade(cfg, "head")
    engine = create_engine(empty_url)
    with engine.begin() as c:
        c.execute(
            text(
                "INSERT INTO studies (id, slug, title, env_id, algo, feedback_budget, queries_per_session,"
                " feedback_every, segment_length, steps, allowed_answers, consent_text, consent_version, task_text,"
                " trainer_options, require_signed_links, max_pending_runs, inactive_after_s, created_at) VALUES (1,"
                " 's', 't', 'metaworld/window-open', 'adloss', 4, 2, 500, 10, 2000, '[\"left\", \"right\"]', 'c',"
                f" '1', 't', '{{}}', false, 50, 1800, '{T}')"
            )
        )
        c.execute(text(f"INSERT INTO participants (study_id, external_id, created_at) VALUES (1, 'a', '{T}')"))
    with pytest.raises(IntegrityError), engine.begin() as c:
        c.execute(text(f"INSERT INTO participants (study_id, external_id, created_at) VALUES (1, 'a', '{T}')"))
    if empty_url.startswith("sqlite"):
        with engine.connect() as c:
            sql = c.execute(text("SELECT sql FROM sqlite_master WHERE name = 'query_pairs'")).scalar_one()
        assert "AUTOINCREMENT" in sql
    engine.dispose()


def test_a_foreign_key_violation_rolls_the_whole_upgrade_back_on_sqlite(tmp_path):
    """migrations/env.py checks the foreign keys inside the migrations' transaction: a label pointing at no pair
    (made with foreign keys off) makes the upgrade fail and leaves the database at 0005, as it was."""
    url = f"sqlite:///{tmp_path / 'fk.db'}"
    cfg = Config(str(ROOT / "alembic.ini"))
    cfg.set_main_option("sqlalchemy.url", url)
    command.upgrade(cfg, "0005")
    engine = create_engine(url)  # the plain driver: foreign keys off
    with engine.begin() as c:
        c.execute(
            text(
                "INSERT INTO labels (id, query_id, participant_id, choice, y, response_ms, created_at)"
                f" VALUES (1, 999, 999, 'left', 0.0, 5, '{T}')"
            )
        )
    with pytest.raises(RuntimeError, match="foreign keys point nowhere"):
        command.upgrade(cfg, "head")
    with engine.connect() as c:
        assert c.execute(text("SELECT version_num FROM alembic_version")).scalar_one() == "0005"
        cols = [r[1] for r in c.execute(text("PRAGMA table_info(runs)"))]
        assert "arm" not in cols and "sequence" not in cols
        assert c.execute(text("SELECT count(*) FROM labels")).scalar_one() == 1
        assert c.execute(text("PRAGMA foreign_keys")).scalar_one() == 0  # this connection's own setting
    engine.dispose()
