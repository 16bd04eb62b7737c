"""Settings, errors, roles, password hashing and the login throttle: no web, no database.

Imported by every layer above; imports only ``server.db.read_cache``.
"""
