"""A planner module that needs a package nobody has (tests/test_plugins.py)."""

import oed_no_such_dependency  # noqa: F401

Planner = None
