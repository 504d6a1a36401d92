"""Plugin discovery through pluggy and the registry of what plugins provide.

Built-ins and third-party packages are found the same way: entry points of the
group ``oed``. A plugin that fails to import or breaks a hook contract is named
in a `PluginError`.
"""

from __future__ import annotations

import functools
import inspect
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any, Callable

import pluggy

from oed import hookspecs
from oed.errors import PluginError

GROUP = "oed"
KINDS = ("models", "criteria", "vehicles", "transcriptions", "solvers", "simulators", "estimators")
NOUN = {"models": "model", "criteria": "criterion", "vehicles": "vehicle", "transcriptions": "transcription",
        "solvers": "solver", "simulators": "simulator", "estimators": "estimator"}


@dataclass(frozen=True)
class Entry:
    kind: str
    name: str
    factory: Callable[..., Any]
    plugin: str  # entry-point name
    package: str  # distribution providing it, with version

    def create(self, **options):
        return self.factory(**options)


class Registry:
    """All models, criteria, vehicles, transcriptions and solvers, by name."""

    def __init__(self, manager: pluggy.PluginManager, packages: dict[str, str]):
        self.manager = manager
        self.entries: dict[str, dict[str, Entry]] = {kind: {} for kind in KINDS}
        for kind in KINDS:
            hook = getattr(manager.hook, f"oed_{kind}")
            for impl in hook.get_hookimpls():
                try:
                    provided = impl.function()
                except Exception as exc:  # a plugin's bug, named
                    raise PluginError(f"plugin '{impl.plugin_name}': hook oed_{kind} raised {exc!r}") from exc
                if not isinstance(provided, dict):
                    raise PluginError(
                        f"plugin '{impl.plugin_name}': hook oed_{kind} must return a dict of name -> factory, "
                        f"got {type(provided).__name__}"
                    )
                for name, factory in provided.items():
                    if name in self.entries[kind]:
                        other = self.entries[kind][name]
                        raise PluginError(
                            f"{NOUN[kind]} '{name}' is provided by both "
                            f"plugin '{other.plugin}' and plugin '{impl.plugin_name}'"
                        )
                    self.entries[kind][name] = Entry(kind, name, factory, impl.plugin_name, packages.get(impl.plugin_name, '?'))

    def get(self, kind: str, name: str, field: str) -> Entry:
        from oed.errors import InputError

        try:
            return self.entries[kind][name]
        except KeyError:
            allowed = ", ".join(sorted(self.entries[kind])) or "(none installed)"
            raise InputError(field, f"unknown {NOUN[kind]} '{name}'; installed: {allowed}") from None

    def create(self, kind: str, name: str, field: str, **options):
        return self.get(kind, name, field).create(**options)

    def names(self, kind: str) -> list[str]:
        return sorted(self.entries[kind])


def _keywords(function) -> tuple[list[str] | None, bool]:
    """(parameter names, takes **kwargs) of `function`; (None, False) if it has no signature."""
    try:
        parameters = inspect.signature(function).parameters
    except (TypeError, ValueError):  # some builtins
        return None, False
    return [k for k in parameters if k != "self"], any(p.kind is inspect.Parameter.VAR_KEYWORD
                                                       for p in parameters.values())


def accepts(function, name: str) -> bool:
    """Whether `function` takes a keyword argument `name` (or any keyword)."""
    names, takes_any = _keywords(function)
    return takes_any or (names is not None and name in names)


def create_plugin(kind: str, name: str, where: str, options: dict | None = None):
    """Build plugin `name` of `kind` from a case-file table `where`; a bad name or option names its field."""
    from oed.errors import InputError
    from oed.validate import check_options

    options = options or {}
    entry = registry().get(kind, name, f"{where}.name")
    names, takes_any = _keywords(entry.factory)
    if names is not None and not takes_any:
        for key in options:
            if key not in names:
                allowed = ", ".join(names) or "none"
                raise InputError(f"{where}.{key}", f"unknown option of {NOUN[kind]} '{name}'; allowed: {allowed}")
    check_options(entry.factory, options, where)
    return entry.create(**options)


def discover() -> Registry:
    """Load every plugin of the entry-point group and collect what it provides."""
    manager = pluggy.PluginManager(GROUP)
    packages: dict[str, str] = {}
    manager.add_hookspecs(hookspecs)
    # Our own loop instead of load_setuptools_entrypoints: it can name the
    # entry point whose import fails.
    for ep in entry_points(group=GROUP):
        if manager.get_plugin(ep.name) is not None:
            continue
        origin = f"entry point '{ep.name} = {ep.value}'" + (f" of package {ep.dist.name}" if ep.dist else "")
        try:
            plugin = ep.load()
        except Exception as exc:
            raise PluginError(f"plugin {origin} failed to load: {type(exc).__name__}: {exc}") from exc
        try:
            manager.register(plugin, name=ep.name)
        except pluggy.PluginValidationError as exc:
            raise PluginError(f"plugin {origin} breaks a hook contract: {_one_line(exc)}") from exc
        unknown = [caller.name for caller in manager.get_hookcallers(plugin) or [] if not caller.has_spec()]
        if unknown:  # pluggy would only notice at check_pending(), without naming the entry point
            raise PluginError(f"plugin {origin} implements unknown hook(s) {', '.join(unknown)}; "
                              f"known hooks: {', '.join(_hook_names())}")
        packages[ep.name] = f"{ep.dist.name} {ep.dist.version}" if ep.dist else "?"
    return Registry(manager, packages)


def _one_line(exc: Exception) -> str:
    return "; ".join(line.strip() for line in str(exc).splitlines() if line.strip())


def _hook_names() -> list[str]:
    return sorted(name for name in dir(hookspecs) if name.startswith("oed_"))


@functools.lru_cache(maxsize=1)
def registry() -> Registry:
    """The process-wide registry, built on first use."""
    return discover()
