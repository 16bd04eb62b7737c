"""The database: SQLAlchemy models, the engine (SQLite or PostgreSQL), migrations, read cache.

The bottom layer with ``schemas`` and ``core``; imports nothing of the server above it.
"""
