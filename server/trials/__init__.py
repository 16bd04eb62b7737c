"""Trials: the manager (one trial at a time), the runner, recording, disk space and dry-runs.

Used by the services and the API; imports crud, domain and db below it, never the API.
"""
