"""The old import paths of modules that moved into oed's subpackages (as Pyomo's relocated modules).

Each old path (``oed/loop.py``, say) is a shim of two lines: importing it warns once with a
DeprecationWarning that names the new place, and gives the new module itself, so every object, private
names included, is the same under both names and a patch through the old name reaches the code.
"""

from __future__ import annotations

import importlib
import sys
import warnings
from types import ModuleType


def relocated(old: str, new: str) -> ModuleType:
    """Make the module being imported as `old` the module `new`, warning the importer where it went."""
    # stacklevel 3: past this function and the shim, to the line that imported the old path
    # (the import system's own frames are skipped by `warnings`)
    warnings.warn(f"{old} moved to {new}; import it from there", DeprecationWarning, stacklevel=3)
    module = importlib.import_module(new)
    sys.modules[old] = module
    return module
