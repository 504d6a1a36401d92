"""A plugin module whose hook name is misspelt: `oed_criterion` instead of `oed_criteria`.

tests/test_plugins.py points an entry point here.
"""

from oed import hookimpl


@hookimpl
def oed_criterion():
    return {}
