"""Errors that `oed` reports to users as one clear line."""

import re

# numpy >= 2 writes a scalar's repr as np.float64(0.5); a message shows the number as the user wrote it
_NUMPY_SCALAR = re.compile(r"np\.(?:float|int|uint|bool|complex|str)_?\d*\(([^()]*)\)")


def plain(message: str) -> str:
    """`message` with numpy scalar reprs (np.float64(0.5)) written as plain numbers (0.5)."""
    return _NUMPY_SCALAR.sub(r"\1", message)


class OedError(Exception):
    """Base class of every error `oed` raises on purpose."""


class InputError(OedError, ValueError):
    """Bad user input; names the offending field and what is allowed.

    `field` is a dotted path into the case or call (e.g. ``sensors[1].sigma``).
    """

    def __init__(self, field: str, message: str):
        message = plain(message)
        self.field = field
        self.message = message
        # a message that already begins with its field (a file's path, say) names it once
        super().__init__(message if message.startswith(f"{field}: ") else f"{field}: {message}")


class PluginError(OedError):
    """A plugin failed to load, broke a hook contract, or a name is unknown."""


class SolverError(OedError):
    """A numerical solver failed; the message carries its status."""


class OutputError(OedError):
    """A result could not be written; names the path. Earlier results there are left intact."""

    def __init__(self, path: str, message: str):
        self.path = path
        super().__init__(f"{path}: {message}")


class Interrupted(OedError):
    """The run was stopped (Ctrl-C or SIGTERM) before anything could be kept."""
