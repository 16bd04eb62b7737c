"""``python -m controller.view --station S --port P``: the viewer process (see app.py)."""

from __future__ import annotations

import sys

from controller.view.app import main

if __name__ == "__main__":
    sys.exit(main())
