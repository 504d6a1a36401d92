"""Errors that `oed` reports to users as one clear line."""


class OedError(Exception):
    """Base class of every error `oed` raises on purpose."""


class InputError(OedError, ValueError):
    """Bad user input; names the offending field and what is allowed.

    `field` is a dotted path into the case or call (e.g. ``sensors[1].sigma``).
    """

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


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
