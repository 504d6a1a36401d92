"""Moved to `oed.closedloop.measurements`: this old path warns (DeprecationWarning) and gives that module."""

from oed._moved import relocated

relocated(__name__, "oed.closedloop.measurements")
