"""LIMPACT server: clinical record, authentication, audit trail and the operator API.

``server.app.create_app`` builds the FastAPI app; ``server.cli.main`` is ``limpact serve``,
``limpact user`` and ``limpact audit``. The server imports the controller's pure modules
(device, anthropometry, link, safety); the controller never imports the server.
"""

__all__ = ["__version__"]

__version__ = "0.1.0"
