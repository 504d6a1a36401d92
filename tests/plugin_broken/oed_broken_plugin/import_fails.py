"""A plugin module that cannot be imported (tests/test_plugins.py points an entry point here)."""

import oed_no_such_dependency  # noqa: F401  -- raises ImportError on import
