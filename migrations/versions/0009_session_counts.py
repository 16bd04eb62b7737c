"""How many sessions there are of each status, kept by triggers, for the session list's count.

The first page of the session list says how many sessions match. With no patient filter that
was ``count(*)`` over the whole table: on the ten-year database (200 000 sessions) an index-only
scan of 25-37 ms on PostgreSQL, in every first page, the largest part of its latency. Now the
table ``session_counts`` holds one row per status with the number of sessions of that status,
and triggers on ``clinical_sessions`` keep it exact in the same transaction as every insert,
delete and change of status (on SQLite and PostgreSQL alike), so the count is a read of two rows.
A patient's count stays a ``count(*)``: it is one short range of an index.

A transaction that creates, deletes or closes a session holds that status's row until it
commits; sessions are created and closed a few times a day per station, so no one waits for it.

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-22
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009"
down_revision: str | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_STATUSES = ("open", "closed")

_PG_FUNCTION = """
CREATE FUNCTION session_counts_keep() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    IF TG_OP IN ('INSERT', 'UPDATE') THEN
        INSERT INTO session_counts (status, n) VALUES (NEW.status, 1)
        ON CONFLICT (status) DO UPDATE SET n = session_counts.n + 1;
    END IF;
    IF TG_OP IN ('DELETE', 'UPDATE') THEN
        UPDATE session_counts SET n = n - 1 WHERE status = OLD.status;
    END IF;
    RETURN NULL;
END $$
"""

_PG_TRIGGERS = (
    "CREATE TRIGGER session_counts_insert_delete AFTER INSERT OR DELETE ON clinical_sessions "
    "FOR EACH ROW EXECUTE FUNCTION session_counts_keep()",
    "CREATE TRIGGER session_counts_status AFTER UPDATE OF status ON clinical_sessions "
    "FOR EACH ROW WHEN (OLD.status IS DISTINCT FROM NEW.status) "
    "EXECUTE FUNCTION session_counts_keep()",
)

_SQLITE_TRIGGERS = (
    """CREATE TRIGGER session_counts_insert AFTER INSERT ON clinical_sessions BEGIN
        INSERT INTO session_counts (status, n) VALUES (NEW.status, 1)
        ON CONFLICT (status) DO UPDATE SET n = n + 1;
    END""",
    """CREATE TRIGGER session_counts_delete AFTER DELETE ON clinical_sessions BEGIN
        UPDATE session_counts SET n = n - 1 WHERE status = OLD.status;
    END""",
    """CREATE TRIGGER session_counts_status AFTER UPDATE OF status ON clinical_sessions
    WHEN OLD.status IS NOT NEW.status BEGIN
        UPDATE session_counts SET n = n - 1 WHERE status = OLD.status;
        INSERT INTO session_counts (status, n) VALUES (NEW.status, 1)
        ON CONFLICT (status) DO UPDATE SET n = n + 1;
    END""",
)


def upgrade() -> None:
    op.create_table(
        "session_counts",
        sa.Column("status", sa.String(8), primary_key=True),
        sa.Column("n", sa.BigInteger(), nullable=False),
    )
    bind = op.get_bind()
    for status in _STATUSES:  # the rows exist before anyone counts: no insert race at first
        bind.execute(
            sa.text(
                f"INSERT INTO session_counts (status, n) SELECT '{status}', count(*) FROM "
                f"clinical_sessions WHERE status = '{status}'"
            )
        )
    if bind.dialect.name == "postgresql":
        bind.execute(sa.text(_PG_FUNCTION))
        for ddl in _PG_TRIGGERS:
            bind.execute(sa.text(ddl))
    else:
        for ddl in _SQLITE_TRIGGERS:
            bind.execute(sa.text(ddl))


def downgrade() -> None:
    bind = op.get_bind()
    if bind.dialect.name == "postgresql":
        bind.execute(sa.text("DROP TRIGGER session_counts_status ON clinical_sessions"))
        bind.execute(sa.text("DROP TRIGGER session_counts_insert_delete ON clinical_sessions"))
        bind.execute(sa.text("DROP FUNCTION session_counts_keep()"))
    else:
        for name in ("session_counts_status", "session_counts_delete", "session_counts_insert"):
            bind.execute(sa.text(f"DROP TRIGGER {name}"))
    op.drop_table("session_counts")
