"""``python -m oed``: the command line, as the ``oed`` script (for an environment whose scripts are not on PATH)."""

from oed.cli import main

raise SystemExit(main())
