"""Keyword-only data functions over the models (``create_user(*, session, ...)``).

They flush but never commit: the caller (a route or a service) commits once at the end, so a
failed request leaves nothing half-written. Every create, update and delete appends its audit
row in the same transaction. Used by the services and the layers above; imports domain and db.
"""
