"""Moved to `oed.core.model`: this old path warns (DeprecationWarning) and gives that module."""

from oed._moved import relocated

relocated(__name__, "oed.core.model")
