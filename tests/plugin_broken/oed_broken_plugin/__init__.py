"""A broken `oed` plugin: the hook `oed_criteria` takes no argument, this one a misspelt one.

The submodules break in the other ways (tests/test_plugins.py points entry
points at them): import_fails cannot be imported, misspelt_hook names a hook
that does not exist.
"""

from oed import hookimpl


@hookimpl
def oed_criteria(optoins):  # misspelt, and the spec has no argument at all
    return {}
