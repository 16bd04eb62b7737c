"""``python -m controller.cli``: the ``limpact`` command line."""

from controller.cli import main

raise SystemExit(main())
