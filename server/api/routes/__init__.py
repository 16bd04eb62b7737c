"""The API's routers, one module per resource (mounted under /api/v1 by server.api.main)."""
