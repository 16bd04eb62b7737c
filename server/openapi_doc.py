"""Write the server's OpenAPI document as JSON: ``python -m server.openapi_doc [FILE]``.

The console's API types (web/src/api/schema.d.ts) are generated from this document by
``npm run gen:api`` in ``web/``; tests/web/test_api_types.py fails when they are out of date.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path
from typing import Any


def document() -> dict[str, Any]:
    """The OpenAPI document of an app built on a throwaway SQLite database."""
    from server.app import create_app
    from server.core.config import Settings

    with tempfile.TemporaryDirectory() as d:
        app = create_app(Settings(data_dir=Path(d), database_url=None), monitor=False)
        try:
            return app.openapi()
        finally:
            app.state.services.db.close()


def _main(argv: list[str]) -> int:
    text = json.dumps(document(), indent=1, sort_keys=False) + "\n"
    if argv:
        Path(argv[0]).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(_main(sys.argv[1:]))
