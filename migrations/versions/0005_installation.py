"""The installation: one row with the fingerprint of the key the database was created with.

Every station of an installation must key its tokens and the audit chain with the same key; a
server or command whose key's fingerprint differs refuses to start (docs/installation.md). The
row is written by the first server or command on the database, not here: a migration does not
know the key. An existing database gets it at its next start, once its key has been checked
against the audit trail (server/domain/installation.py).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-22
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

from server.db.models import UTCDateTime

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "installation",
        sa.Column("id", sa.Integer(), autoincrement=False, nullable=False),
        sa.Column("key_fingerprint", sa.String(length=64), nullable=False),
        sa.Column("created_at", UTCDateTime(), nullable=False),
        sa.Column("created_by", sa.String(length=200), nullable=False),
        sa.PrimaryKeyConstraint("id"),
        sa.CheckConstraint("id = 1", name="installation_single_row"),
    )


def downgrade() -> None:
    op.drop_table("installation")
