"""study design (issue 17): conditions with random assignment, left/right placement, control pairs, outcomes, wording

- ``studies.arms`` (the study's conditions, JSON; empty: the one condition of the study's own algo and env),
  ``assignment`` (blocked: each participant one arm, balanced in seeded blocks; within: every participant every arm,
  in a counterbalanced order), ``assignment_seed``, ``block_size``; ``randomise_placement`` (existing studies: off);
  ``controls`` (gold and repeated pairs, JSON), ``watch_before_answer``, ``comprehension`` (JSON),
  ``outcome_codes`` (Prolific completion codes per outcome, JSON), ``wording`` (JSON), ``definition_version`` and
  ``definition_hash`` (of the participant-facing wording and the design; existing studies: version 1, hash empty).
- ``study_versions``: every version of a study's definition, by hash (a wording change makes a new one).
- ``participants.arm`` / ``arm_order`` / ``assignment_slot`` (the slot of the randomisation sequence they took; one
  participant per slot) / ``comprehension_passed``.
- ``runs.arm`` and ``runs.sequence`` (0, 1, ...: the participant's nth condition); a participant has one run per
  sequence (the unique (study, participant) becomes (study, participant, sequence)).
- ``query_pairs.swapped``: the pair was shown with segment 1 on the left.
- ``labels.definition_hash``: the study definition the participant answered under.
- ``control_pairs``: gold and repeated pairs shown to a participant, never sent to a worker; each shown under a
  ``public_id`` taken from the query pairs' id space (SQLite: ``query_pairs`` becomes AUTOINCREMENT for that).
- ``feedback_sessions.page_ms``: time the session's page was visible, as the participant's page reported it.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-15
"""

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

SQLITE_NAMES = {"uq": "uq_%(table_name)s_%(column_0_name)s"}
"""Names SQLite's unnamed constraints get in batch mode, so that one can be dropped."""


def _old_runs_unique() -> str:
    insp = sa.inspect(op.get_bind())
    for uc in insp.get_unique_constraints("runs"):
        if uc["column_names"] == ["study_id", "participant_id"]:
            # SQLite's unnamed constraint is named by SQLITE_NAMES in batch mode
            return str(uc["name"] or "uq_runs_study_id")
    raise RuntimeError("runs has no unique (study_id, participant_id) constraint")


def upgrade() -> None:
    with op.batch_alter_table("studies") as batch:
        batch.add_column(sa.Column("arms", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("assignment", sa.String(length=16), nullable=False, server_default="blocked"))
        batch.add_column(sa.Column("assignment_seed", sa.Integer(), nullable=False, server_default="0"))
        batch.add_column(sa.Column("block_size", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("randomise_placement", sa.Boolean(), nullable=False, server_default=sa.false()))
        batch.add_column(sa.Column("controls", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("watch_before_answer", sa.Boolean(), nullable=False, server_default=sa.false()))
        batch.add_column(sa.Column("comprehension", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("outcome_codes", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("wording", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("definition_version", sa.Integer(), nullable=False, server_default="1"))
        batch.add_column(sa.Column("definition_hash", sa.String(length=64), nullable=True))
    op.create_table(
        "study_versions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("definition_hash", sa.String(length=64), nullable=False),
        sa.Column("definition", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(["study_id"], ["studies.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("study_id", "version", name="uq_study_versions_version"),
    )
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("arm", sa.String(length=64), nullable=True))
        batch.add_column(sa.Column("arm_order", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("assignment_slot", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("comprehension_passed", sa.Boolean(), nullable=True))
        batch.create_unique_constraint("uq_participants_assignment_slot", ["study_id", "assignment_slot"])
    old = _old_runs_unique()
    with op.batch_alter_table("runs", naming_convention=SQLITE_NAMES) as batch:
        batch.add_column(sa.Column("arm", sa.String(length=64), nullable=True))
        batch.add_column(sa.Column("sequence", sa.Integer(), nullable=False, server_default="0"))
        batch.drop_constraint(old, type_="unique")
        batch.create_unique_constraint("uq_runs_participant_sequence", ["study_id", "participant_id", "sequence"])
    # SQLite: query_pairs is rebuilt AUTOINCREMENT so that its id counter (sqlite_sequence) can hand control pairs
    # ids of the same space that no pair will ever take (PostgreSQL: its id sequence does)
    sqlite = op.get_bind().dialect.name == "sqlite"
    with op.batch_alter_table(
        "query_pairs", recreate="always" if sqlite else "auto", table_kwargs={"sqlite_autoincrement": True}
    ) as batch:
        batch.add_column(sa.Column("swapped", sa.Boolean(), nullable=False, server_default=sa.false()))
    with op.batch_alter_table("labels") as batch:
        batch.add_column(sa.Column("definition_hash", sa.String(length=64), nullable=True))
    with op.batch_alter_table("feedback_sessions") as batch:
        batch.add_column(sa.Column("page_ms", sa.Integer(), nullable=True))
    op.create_table(
        "control_pairs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("participant_id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("session_id", sa.Integer(), nullable=False),
        sa.Column("after_labels", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(length=8), nullable=False),
        sa.Column("public_id", sa.Integer(), nullable=False),
        sa.Column("source_query_id", sa.Integer(), nullable=True),
        sa.Column("clip0", sa.String(length=64), nullable=False),
        sa.Column("clip1", sa.String(length=64), nullable=False),
        sa.Column("swapped", sa.Boolean(), nullable=False),
        sa.Column("expected", sa.String(length=8), nullable=True),
        sa.Column("true_return0", sa.Float(), nullable=True),
        sa.Column("true_return1", sa.Float(), nullable=True),
        sa.Column("choice", sa.String(length=16), nullable=True),
        sa.Column("agrees", sa.Boolean(), nullable=True),
        sa.Column("response_ms", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("answered_at", sa.DateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(["participant_id"], ["participants.id"], ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["run_id"], ["runs.id"], ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["session_id"], ["feedback_sessions.id"], ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["clip0"], ["clips.sha256"]),
        sa.ForeignKeyConstraint(["clip1"], ["clips.sha256"]),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("session_id", "after_labels", "kind", name="uq_control_pairs_slot"),
        sa.UniqueConstraint("public_id", name="uq_control_pairs_public_id"),
    )
    with op.batch_alter_table("control_pairs") as batch:
        batch.create_index("ix_control_pairs_participant_id", ["participant_id"], unique=False)


def downgrade() -> None:
    op.drop_table("control_pairs")
    with op.batch_alter_table("feedback_sessions") as batch:
        batch.drop_column("page_ms")
    with op.batch_alter_table("labels") as batch:
        batch.drop_column("definition_hash")
    with op.batch_alter_table("query_pairs") as batch:
        batch.drop_column("swapped")
    with op.batch_alter_table("runs") as batch:
        batch.drop_constraint("uq_runs_participant_sequence", type_="unique")
        batch.create_unique_constraint("uq_runs_study_participant", ["study_id", "participant_id"])
        batch.drop_column("sequence")
        batch.drop_column("arm")
    with op.batch_alter_table("participants") as batch:
        batch.drop_constraint("uq_participants_assignment_slot", type_="unique")
        for c in ("comprehension_passed", "assignment_slot", "arm_order", "arm"):
            batch.drop_column(c)
    op.drop_table("study_versions")
    with op.batch_alter_table("studies") as batch:
        for c in (
            "definition_hash",
            "definition_version",
            "wording",
            "outcome_codes",
            "comprehension",
            "watch_before_answer",
            "controls",
            "randomise_placement",
            "block_size",
            "assignment_seed",
            "assignment",
            "arms",
        ):
            batch.drop_column(c)
