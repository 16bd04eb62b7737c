"""LIMPACT server: clinical record, authentication, audit trail and the operator API.

Layers, top to bottom (import-linter contracts in pyproject.toml): ``cli``/``roles_doc``,
``app`` (``create_app``), ``api``, ``services``, ``exports``/``trials``/``station``, ``crud``,
``domain``, ``schemas``/``core``/``db``. The server imports the controller's public modules
(device, anthropometry, commands, the link, safety, protocols); never the other way.
"""

__all__ = ["__version__"]

__version__ = "0.1.0"
