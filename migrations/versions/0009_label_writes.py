"""SQLite: a label's write is one statement (issue 16: each call into SQLite under the writer lock gives up the GIL)

``label_writes`` is a view that is only ever inserted into: its INSTEAD OF trigger does what a label's write does,
as PostgreSQL's one statement of data-modifying CTEs does (server/labels/service.py): the insert into ``labels``,
deciding ownership, the end of the study and exactly-once (the pair must be the run's, the participant unfinished,
the query unlabelled: ``ON CONFLICT (query_id) DO NOTHING``), and, only when it stored the row, the pair's
``labelled`` flag (migration 0008), the session's counter (and its status and completion time when it reaches its
size) and the participant's ``labels_given``. Each UPDATE runs only if the statement before it changed one row
(``changes()`` within a trigger's body counts the body's last statement). A plain INSERT into ``labels`` (the ORM,
imports, tests) moves nothing: only an insert into the view does.

The trigger's body names ``labels``, ``query_pairs``, ``feedback_sessions`` and ``participants`` and their columns:
a later migration that recreates one of them (alembic's batch mode on SQLite) keeps the names, and one that renames
a column must recreate the trigger. PostgreSQL: nothing (its write is already one statement).

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-25
"""

from alembic import op

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None

COLUMNS = (
    "query_id",
    "run_id",
    "session_id",
    "participant_id",
    "choice",
    "y",
    "response_ms",
    "goal_answer",
    "definition_hash",
    "created_at",
)

VIEW = f"CREATE VIEW label_writes ({', '.join(COLUMNS)}) AS SELECT {', '.join(['NULL'] * len(COLUMNS))} WHERE 0"

TRIGGER = """
CREATE TRIGGER label_writes_store INSTEAD OF INSERT ON label_writes
BEGIN
    INSERT INTO labels (query_id, participant_id, choice, y, response_ms, goal_answer, definition_hash, created_at)
    SELECT query_pairs.id, participants.id, NEW.choice, NEW.y, NEW.response_ms, NEW.goal_answer,
           NEW.definition_hash, NEW.created_at
    FROM query_pairs JOIN participants ON participants.id = NEW.participant_id AND participants.finished_at IS NULL
    WHERE query_pairs.id = NEW.query_id AND query_pairs.run_id = NEW.run_id
    ON CONFLICT (query_id) DO NOTHING;
    UPDATE query_pairs SET labelled = 1 WHERE id = NEW.query_id AND changes() = 1;
    UPDATE feedback_sessions
    SET labelled = labelled + 1,
        status = CASE WHEN labelled + 1 >= size AND status = 'open' THEN 'labelled' ELSE status END,
        completed_at = CASE WHEN labelled + 1 >= size AND status = 'open' THEN NEW.created_at ELSE completed_at END
    WHERE id = NEW.session_id AND changes() = 1;
    UPDATE participants SET labels_given = labels_given + 1 WHERE id = NEW.participant_id AND changes() = 1;
END
"""


def upgrade() -> None:
    if op.get_bind().dialect.name != "sqlite":
        return
    op.execute(VIEW)
    op.execute(TRIGGER)


def downgrade() -> None:
    if op.get_bind().dialect.name != "sqlite":
        return
    op.execute("DROP TRIGGER label_writes_store")
    op.execute("DROP VIEW label_writes")
