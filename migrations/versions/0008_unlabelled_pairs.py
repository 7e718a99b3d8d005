"""GET next reads a session's unlabelled pairs from an index (issue 16: its cost grew with the session's labels)

- ``query_pairs.labelled``: the pair has its label; a label's write transaction sets it with the label's insert.
  Existing pairs are backfilled from the labels.
- ``ix_query_pairs_unlabelled``: (session_id, position) of the pairs not labelled (a partial index): the first two
  unlabelled pairs of a session are its first two entries, where the anti-join over the labels probed every labelled
  pair of the session first (one probe each: a 1,000-pair session's GET next took 4.7 ms at its start and 11 ms
  600 labels later on PostgreSQL, docs/benchmarks.md "Tenth pass").

PostgreSQL only: ``query_pairs`` now takes one UPDATE per label (the flag), which cannot be a HOT update (the flag
is in the partial index's condition), so it is vacuumed after 5% dead rows (docs/operations.md, "PostgreSQL
tuning"), as the other tables updated per label are; its old row versions and index entries are then cleared
about every 20th label of its size instead of every 5th.

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-25
"""

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None

# as SQLAlchemy writes "not labelled" on each (SQLite has no boolean type); SQLite uses a partial index only for a
# query whose WHERE clause contains the index's condition as written
ON_SQLITE, ON_POSTGRESQL = sa.text("labelled = 0"), sa.text("NOT labelled")


def upgrade() -> None:
    with op.batch_alter_table("query_pairs") as batch:
        batch.add_column(sa.Column("labelled", sa.Boolean(), nullable=False, server_default="0"))
    op.execute("UPDATE query_pairs SET labelled = EXISTS (SELECT 1 FROM labels WHERE labels.query_id = query_pairs.id)")
    op.create_index(
        "ix_query_pairs_unlabelled",
        "query_pairs",
        ["session_id", "position"],
        unique=False,
        sqlite_where=ON_SQLITE,
        postgresql_where=ON_POSTGRESQL,
    )
    if op.get_bind().dialect.name == "postgresql":
        op.execute("ALTER TABLE query_pairs SET (autovacuum_vacuum_scale_factor = 0.05)")


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.execute("ALTER TABLE query_pairs RESET (autovacuum_vacuum_scale_factor)")
    op.drop_index("ix_query_pairs_unlabelled", table_name="query_pairs")
    with op.batch_alter_table("query_pairs") as batch:
        batch.drop_column("labelled")
