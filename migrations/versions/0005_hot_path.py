"""the study server's hot path (issue 16): placeholder, filled by that work

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-15
"""

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    pass


def downgrade() -> None:
    pass
