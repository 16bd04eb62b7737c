"""Stations: each station of the installation as its running server reports it; trials record
the station and the server that ran them (docs/stations.md).

Old trials keep ``station`` and ``server_id`` NULL (recovery then reads the session's station).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-22
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

from server.db.models import UTCDateTime

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "stations",
        sa.Column("name", sa.String(32), primary_key=True),
        sa.Column("server_id", sa.String(36), nullable=False),
        sa.Column("host", sa.String(255), nullable=False),
        sa.Column("pid", sa.Integer(), nullable=False),
        sa.Column("started_at", UTCDateTime(), nullable=False),
        sa.Column("last_seen_at", UTCDateTime(), nullable=False),
        sa.Column("stopped_at", UTCDateTime(), nullable=True),
        sa.Column("backend", sa.String(8), nullable=False),
        sa.Column("controller_alive", sa.Boolean(), nullable=False),
        sa.Column("safety_state", sa.String(16), nullable=True),
        sa.Column("mode", sa.String(16), nullable=True),
        sa.Column("latched_fault", sa.Boolean(), nullable=False),
        sa.Column("faults", sa.String(500), nullable=False),
        sa.Column("session_id", sa.String(36), nullable=True),
        sa.Column("trial_id", sa.String(36), nullable=True),
        sa.Column("operator_username", sa.String(64), nullable=True),
    )
    op.create_index("ix_stations_last_seen_at", "stations", ["last_seen_at"])
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("station", sa.String(32), nullable=True))
        batch.add_column(sa.Column("server_id", sa.String(36), nullable=True))
        batch.create_index("ix_trials_station", ["station"])


def downgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.drop_index("ix_trials_station")
        batch.drop_column("server_id")
        batch.drop_column("station")
    op.drop_table("stations")
