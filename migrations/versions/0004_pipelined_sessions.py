"""pipelined sessions and abandonment: the loop of each feedback session, the env steps it was answered and trained at

- ``feedback_sessions.loop``: synchronous (the agent stopped while the session was labelled) or pipelined.
- ``feedback_sessions.answered_step`` / ``trained_step``: the env step at which the session's last label reached the
  trainer and the step at which the reward model learned from it (``step`` is the step at which it was asked).
  Empty until the worker reports them, and for sessions trained before this migration.
- ``studies.inactive_after_s``: a participant who owes an answer or a session's decision for this long is marked
  abandoned and their run ends (existing studies get 1800 s; 0 = never).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-15
"""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("feedback_sessions") as batch:
        batch.add_column(sa.Column("loop", sa.String(length=16), nullable=True))
        batch.add_column(sa.Column("answered_step", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("trained_step", sa.Integer(), nullable=True))
    with op.batch_alter_table("studies") as batch:
        batch.add_column(sa.Column("inactive_after_s", sa.Integer(), nullable=False, server_default="1800"))


def downgrade() -> None:
    with op.batch_alter_table("studies") as batch:
        batch.drop_column("inactive_after_s")
    with op.batch_alter_table("feedback_sessions") as batch:
        batch.drop_column("trained_step")
        batch.drop_column("answered_step")
        batch.drop_column("loop")
