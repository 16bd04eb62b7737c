"""Perturbation protocols: signals, the protocol model and compiler, the built-in library, dry-runs.

Public to the server: ``protocol`` (validate, compile), ``library`` and ``dryrun``.
"""
