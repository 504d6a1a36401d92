"""Moved to `oed.study.montecarlo`: this old path warns (DeprecationWarning) and gives that module;
``python -m oed.montecarlo`` runs ``python -m oed.study.montecarlo``."""

import runpy
import warnings

from oed._moved import relocated

if __name__ == "__main__":
    warnings.warn("oed.montecarlo moved to oed.study.montecarlo; run python -m oed.study.montecarlo", DeprecationWarning, stacklevel=1)
    runpy.run_module("oed.study.montecarlo", run_name="__main__", alter_sys=True)
else:
    relocated(__name__, "oed.study.montecarlo")
