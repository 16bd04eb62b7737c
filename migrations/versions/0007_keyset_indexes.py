"""Indexes for keyset pagination of the session list and the filtered audit listing.

A keyset page is "the rows after the previous page's last key, in the list's order": one range
scan of an index on the filter and the sort key, however deep the page. The session list is
sorted by ``(created_at, id)`` newest first, whole, by patient or by status; the audit listing
by ``seq`` newest first, filtered by action, user name or target. The patient list pages by its
unique ``code`` and a session's trials by the unique ``(session_id, run)``: both have theirs.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-22
"""

from __future__ import annotations

from collections.abc import Sequence

from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_INDEXES = (
    ("ix_clinical_sessions_created_id", "clinical_sessions", ["created_at", "id"]),
    (
        "ix_clinical_sessions_patient_created_id",
        "clinical_sessions",
        ["patient_id", "created_at", "id"],
    ),
    ("ix_clinical_sessions_status_created_id", "clinical_sessions", ["status", "created_at", "id"]),
    ("ix_audit_log_action_seq", "audit_log", ["action", "seq"]),
    ("ix_audit_log_username_seq", "audit_log", ["username", "seq"]),
    ("ix_audit_log_target_seq", "audit_log", ["target_type", "target_id", "seq"]),
)


def upgrade() -> None:
    for name, table, columns in _INDEXES:
        op.create_index(name, table, columns)


def downgrade() -> None:
    for name, table, _ in reversed(_INDEXES):
        op.drop_index(name, table_name=table)
