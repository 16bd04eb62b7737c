"""Exports: the session bundle, its BIDS layout, and the portable database export and import.

Used by the services and the API; reads recordings through ``server.trials.recording``.
"""
