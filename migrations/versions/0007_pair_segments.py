"""segments reach the server, and a study's data becomes a release (issue 18)

- ``pair_segments``: the arrays of each query pair's two segments (observations, actions, per-step true rewards) as
  the worker uploaded them: one compressed ``.npz`` archive per pair, keyed by the pair's place in its session
  (unique (session_id, position)), with the segment ids, the length and dimensions its headers gave, and its size.
- ``feedback_sessions.render``: the render settings the worker made the session's clips with (a release names them).
- ``feedback_sessions.margin``: the trainer's feedback margin when the session was asked (B-Pref's: the scale of the
  skip and equal thresholds; a fitted teacher needs it), as the worker reports it (null: not reported).
- ``studies.licence``: the licence of the study's released data (the study file's optional ``licence``).
- ``studies.release_salt``: the secret salt of the participant hashes in the study's releases; existing studies get
  a random one here (each its own), new ones at creation.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-15
"""

import secrets

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "pair_segments",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("session_id", sa.Integer(), nullable=False),
        sa.Column("position", sa.Integer(), nullable=False),
        sa.Column("segment0", sa.String(length=64), nullable=False),
        sa.Column("segment1", sa.String(length=64), nullable=False),
        sa.Column("length", sa.Integer(), nullable=False),
        sa.Column("obs_dim", sa.Integer(), nullable=False),
        sa.Column("act_dim", sa.Integer(), nullable=False),
        sa.Column("size", sa.Integer(), nullable=False),
        sa.Column("data", sa.LargeBinary(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(["run_id"], ["runs.id"], ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["session_id"], ["feedback_sessions.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("session_id", "position", name="uq_pair_segments_slot"),
    )
    op.create_index("ix_pair_segments_run_id", "pair_segments", ["run_id"], unique=False)
    with op.batch_alter_table("feedback_sessions") as batch:
        batch.add_column(sa.Column("render", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("margin", sa.Float(), nullable=True))
    with op.batch_alter_table("studies") as batch:
        batch.add_column(sa.Column("licence", sa.String(length=200), nullable=True))
        batch.add_column(sa.Column("release_salt", sa.String(length=64), nullable=True))
    bind = op.get_bind()
    studies = sa.table("studies", sa.column("id", sa.Integer()), sa.column("release_salt", sa.String()))
    for (study_id,) in bind.execute(sa.select(studies.c.id)).all():
        bind.execute(studies.update().where(studies.c.id == study_id).values(release_salt=secrets.token_hex(32)))


def downgrade() -> None:
    with op.batch_alter_table("studies") as batch:
        batch.drop_column("release_salt")
        batch.drop_column("licence")
    with op.batch_alter_table("feedback_sessions") as batch:
        batch.drop_column("margin")
        batch.drop_column("render")
    op.drop_index("ix_pair_segments_run_id", table_name="pair_segments")
    op.drop_table("pair_segments")
