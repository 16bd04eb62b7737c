"""LIMPACT controller: the 1 kHz control stack, its backends, the real-time process and tools.

Rooms: ``control`` (the tick), ``sim`` and ``hw`` (backends), ``rt`` (the process and the link),
``protocols``, ``design`` (offline), ``cli``; shared facts in ``device``, ``checks``, ``backend``,
``commands``, ``anthropometry``. Nothing here imports ``server`` or a web framework
(import-linter contracts in pyproject.toml; docs/architecture.md).
"""

__version__ = "0.1.0"
