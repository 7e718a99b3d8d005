"""participant hardening: signed participant links, a cap on pending runs, revocable participant sessions

- ``studies.require_signed_links``: a ``pid`` entry must carry the link signature of ``prefstudy study link``.
  Studies that exist before this migration keep open ``pid`` entry (false), so their links keep working; new
  studies default to true (``StudyCreate``).
- ``studies.max_pending_runs``: consent is refused while the study has this many unclaimed runs.
- ``participants.session_nonce``: part of every participant cookie; rotating it revokes the participant's sessions.
  Each existing participant gets a random one (the cookies issued before this migration are no longer valid: their
  holders open their study link again).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-20
"""

import secrets

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("studies") as batch:
        batch.add_column(sa.Column("require_signed_links", sa.Boolean(), nullable=False, server_default="0"))
        batch.add_column(sa.Column("max_pending_runs", sa.Integer(), nullable=False, server_default="50"))
    # added in place, never by recreating the table: on SQLite (foreign keys on) dropping the old participants table
    # would cascade to their runs and labels
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("session_nonce", sa.String(length=64), nullable=False, server_default=""))
    participants = sa.table("participants", sa.column("id", sa.Integer), sa.column("session_nonce", sa.String))
    conn = op.get_bind()
    for (pid,) in conn.execute(sa.select(participants.c.id)).all():
        conn.execute(
            participants.update().where(participants.c.id == pid).values(session_nonce=secrets.token_urlsafe(16))
        )


def downgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        batch.drop_column("session_nonce")
    with op.batch_alter_table("studies") as batch:
        batch.drop_column("max_pending_runs")
        batch.drop_column("require_signed_links")
