"""the study server's hot path (issue 16): counters instead of COUNTs, an index for the waiting page

- ``participants.labels_given``: labels the participant has given (GET next showed a COUNT over their labels).
- ``feedback_sessions.labelled``: labels of the session's pairs; a label's write transaction increments it and marks
  the session labelled when it reaches ``size``, in one atomic UPDATE (no COUNT, no completion race).
- ``runs.session_count``: feedback sessions the run has opened; its current session is ``session_count - 1`` (found
  by the unique (run_id, index) index in the same statement as the participant and the run).
- ``ix_runs_finished_at``: the waiting page's queue estimate counts the runs that ended in the last hour.

Existing rows are backfilled from the tables they summarise.

PostgreSQL only, storage parameters of the tables the hot path grows or updates (docs/operations.md, "PostgreSQL
tuning"): ``labels`` and ``query_pairs`` only grow, so they are analysed and vacuumed (for the visibility map) after
2% / 5% new rows instead of 10% / 20%; ``feedback_sessions`` and ``participants`` take one counter UPDATE per label,
so they keep 20% of each page free (``fillfactor=80``: the new row version stays on its page, a HOT update that
touches no index) and are vacuumed after 5% dead rows.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-15
"""

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("labels_given", sa.Integer(), nullable=False, server_default="0"))
    with op.batch_alter_table("feedback_sessions") as batch:
        batch.add_column(sa.Column("labelled", sa.Integer(), nullable=False, server_default="0"))
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("session_count", sa.Integer(), nullable=False, server_default="0"))
        batch.create_index("ix_runs_finished_at", ["finished_at"], unique=False)
    op.execute(
        "UPDATE participants SET labels_given = "
        "(SELECT count(*) FROM labels WHERE labels.participant_id = participants.id)"
    )
    op.execute(
        "UPDATE feedback_sessions SET labelled = (SELECT count(*) FROM labels JOIN query_pairs "
        "ON query_pairs.id = labels.query_id WHERE query_pairs.session_id = feedback_sessions.id)"
    )
    op.execute(
        'UPDATE runs SET session_count = (SELECT coalesce(max(feedback_sessions."index") + 1, 0) '
        "FROM feedback_sessions WHERE feedback_sessions.run_id = runs.id)"
    )

    if op.get_bind().dialect.name == "postgresql":
        for table, params in TUNING.items():
            op.execute(f"ALTER TABLE {table} SET ({', '.join(f'{k} = {v}' for k, v in params.items())})")


TUNING = {
    "labels": {"autovacuum_analyze_scale_factor": 0.02, "autovacuum_vacuum_insert_scale_factor": 0.05},
    "query_pairs": {"autovacuum_analyze_scale_factor": 0.02, "autovacuum_vacuum_insert_scale_factor": 0.05},
    "feedback_sessions": {"fillfactor": 80, "autovacuum_vacuum_scale_factor": 0.05},
    "participants": {"fillfactor": 80, "autovacuum_vacuum_scale_factor": 0.05},
}


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        for table, params in TUNING.items():
            op.execute(f"ALTER TABLE {table} RESET ({', '.join(params)})")
    with op.batch_alter_table("runs") as batch:
        batch.drop_index("ix_runs_finished_at")
        batch.drop_column("session_count")
    with op.batch_alter_table("feedback_sessions") as batch:
        batch.drop_column("labelled")
    with op.batch_alter_table("participants") as batch:
        batch.drop_column("labels_given")
