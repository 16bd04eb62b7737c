"""Trigram indexes for the patient search on PostgreSQL.

The patient search (``GET /patients?q=``) matches a case-folded substring of the code or the
diagnosis (``lower(code) LIKE '%q%'``), which no B-tree index can serve: on the ten-year
database (20 000 patients) each search was a sequential scan of about 27 ms, twice per request
(the page and its count). A GIN index of the trigrams of each searched expression (the
``pg_trgm`` extension, shipped with PostgreSQL and trusted, so a database owner may create it)
turns it into a bitmap index scan: 0.4 ms for a code, 8 ms for a word a third of the
diagnoses contain (docs/scale.md).

PostgreSQL only: SQLite has no such index, and a station's SQLite database is small. Where the
extension cannot be created (a server without PostgreSQL's contrib modules, or a role that may
not create it) the migration says so in the log and goes on without the indexes: the search
stays correct, only slower.

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-22
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

logger = logging.getLogger("alembic.runtime.migration")

_INDEXES = (
    ("ix_patients_code_trgm", "lower(code)"),
    ("ix_patients_diagnosis_trgm", "lower(coalesce(diagnosis, ''))"),
)


def upgrade() -> None:
    bind = op.get_bind()
    if bind.dialect.name != "postgresql":
        return
    try:
        with bind.begin_nested():
            bind.execute(sa.text("CREATE EXTENSION IF NOT EXISTS pg_trgm"))
    except sa.exc.DBAPIError as exc:
        logger.warning(
            "0008: the pg_trgm extension could not be created (%s); the patient search "
            "works without its trigram indexes, by a sequential scan",
            str(exc.orig).strip().splitlines()[0],
        )
        return
    for name, expression in _INDEXES:
        bind.execute(
            sa.text(f"CREATE INDEX {name} ON patients USING gin (({expression}) gin_trgm_ops)")
        )
    # the planner's statistics of the indexed expressions: without them it guesses a dozen
    # matches for any word and sorts a third of the table instead of walking the code index
    bind.execute(sa.text("ANALYZE patients"))


def downgrade() -> None:
    bind = op.get_bind()
    if bind.dialect.name != "postgresql":
        return
    for name, _ in reversed(_INDEXES):
        bind.execute(sa.text(f"DROP INDEX IF EXISTS {name}"))
