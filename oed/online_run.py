"""Moved to `oed.closedloop.online_run`: this old path warns (DeprecationWarning) and gives that module."""

from oed._moved import relocated

relocated(__name__, "oed.closedloop.online_run")
