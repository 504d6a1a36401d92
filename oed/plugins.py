"""Plugin discovery through pluggy and the registry of what plugins provide.

Built-ins and third-party packages are found the same way: entry points of the
group ``oed``::

    manager = pluggy.PluginManager("oed")
    manager.add_hookspecs(oed.hookspecs)
    ... register every entry point ...

A plugin that fails to import or breaks a hook contract is named in a
`PluginError`: at once by `discover()` (and `oed plugins`); the registry of
every other command (`default_registry`) leaves it out with one warning, and
only a command that asks for a name it does not have then fails, naming it.
Factories may be lazy (`lazy`), so discovery imports no heavy package; a
factory is imported when it is first used, and a missing package is named in
one line. The `Registry` is passed explicitly to whatever needs
plugins; `default_registry()` is the one the command line and `oed.api` use.

A plugin declares the options it takes: a class attribute ``Options``, a
dataclass whose fields are the options' names, types and defaults
(`NoOptions` for none). The declaration is checked when the factory is
registered (a lazy one: when first loaded), and `Registry.create` checks a
case's options against it, once: unknown names and wrong types there, value
ranges in the dataclass's ``__post_init__``. Criteria take no options (they
are built as ``factory()``). A factory without a declaration is registered with
a `PluginOptionsWarning` naming it and takes no options from a case file: the
declaration is the only source of option names (no signature is read).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import logging
import warnings
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any, Callable

import pluggy

from oed import hookspecs
from oed.core.validate import check_options
from oed.errors import InputError, PluginError

GROUP = "oed"
log = logging.getLogger("oed")
KINDS = ("models", "criteria", "vehicles", "planners", "solvers", "simulators", "estimators", "strategies")
NOUN = {"models": "model", "criteria": "criterion", "vehicles": "vehicle", "planners": "planner",
        "solvers": "solver", "simulators": "simulator", "estimators": "estimator",
        "strategies": "strategy"}


#: kinds whose factories take options from a case file (criteria are built without any)
TAKES_OPTIONS = tuple(kind for kind in KINDS if kind != "criteria")




class PluginOptionsWarning(FutureWarning):
    """A plugin that declares no `Options`: it is built with no options from a case file."""


@dataclass(frozen=True)
class NoOptions:
    """The declared options of a plugin that takes none."""


@dataclass(frozen=True)
class Lazy:
    """A factory named by "module:attribute", imported on first use."""

    target: str
    summary: str = ""

    def load(self) -> Callable[..., Any]:
        module, _, attribute = self.target.partition(":")
        return getattr(importlib.import_module(module), attribute)


def lazy(target: str, summary: str = "") -> Lazy:
    """A factory imported only when used: ``lazy("my_package.planner:MyPlanner", "what it does")``."""
    if ":" not in target:
        raise PluginError(f"lazy factory {target!r} must be 'module:attribute'")
    return Lazy(target, summary)


@dataclass
class Entry:
    kind: str
    name: str
    provided: Any  # a factory, or a Lazy one
    plugin: str  # entry-point name
    package: str  # distribution providing it, with version

    @property
    def factory(self) -> Callable[..., Any]:
        if isinstance(self.provided, Lazy):
            try:
                self.provided = self.provided.load()
            except ModuleNotFoundError as exc:
                missing = (exc.name or "?").split(".")[0]
                raise PluginError(f"{NOUN[self.kind]} '{self.name}' (plugin '{self.plugin}' from {self.package}) "
                                  f"needs the Python package '{missing}', which is not installed "
                                  f"(pip install {missing})") from None
            except Exception as exc:
                raise PluginError(f"{NOUN[self.kind]} '{self.name}' (plugin '{self.plugin}' from {self.package}) "
                                  f"failed to load: {type(exc).__name__}: {exc}") from exc
            self.check_declaration()
        return self.provided

    @property
    def label(self) -> str:
        return f"{NOUN[self.kind]} '{self.name}' (plugin '{self.plugin}' from {self.package})"

    @property
    def options(self) -> type | None:
        """The factory's declared `Options` dataclass; None if it declares none (it takes no options)."""
        declared = getattr(self.factory, "Options", None)
        return declared if self.kind in TAKES_OPTIONS else None

    def check_declaration(self) -> None:
        """At registration (a lazy factory: at its first load): `Options`, if declared, must be a dataclass;
        a factory that declares none is named in a `PluginOptionsWarning`."""
        if self.kind not in TAKES_OPTIONS:
            return
        declared = getattr(self.provided, "Options", None)
        if declared is None:  # every built-in declares its Options; a third party's old plugin still works
            warnings.warn(f"{self.label} declares no Options: it takes no options from a case file; declare a "
                          f"class attribute `Options`, a dataclass of its options (oed.plugins.NoOptions for "
                          f"none)", PluginOptionsWarning, stacklevel=3)
        elif not (isinstance(declared, type) and dataclasses.is_dataclass(declared)):
            raise PluginError(f"{self.label}: Options must be a dataclass of its options "
                              f"(oed.plugins.NoOptions for none), got {declared!r}")

    @property
    def summary(self) -> str:
        """First line of the factory's docstring, without importing a lazy one."""
        if isinstance(self.provided, Lazy):
            return self.provided.summary
        doc = (getattr(self.provided, "__doc__", "") or "").strip().splitlines()
        return doc[0] if doc else ""

    def create(self, *args, **options):
        return self.factory(*args, **options)


class Registry:
    """All models, criteria, vehicles, planners and solvers, by name."""

    def __init__(self, manager: pluggy.PluginManager, packages: dict[str, str], broken: dict[str, str] | None = None):
        self.manager = manager
        self.broken = dict(broken or {})  # entry point -> why it was left out (`discover(strict=False)`)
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
                    if not (callable(factory) or isinstance(factory, Lazy)):
                        raise PluginError(f"plugin '{impl.plugin_name}': {NOUN[kind]} '{name}' is not a factory "
                                          f"(got {type(factory).__name__})")
                    entry = Entry(kind, name, factory, impl.plugin_name, packages.get(impl.plugin_name, '?'))
                    if not isinstance(factory, Lazy):
                        entry.check_declaration()
                    self.entries[kind][name] = entry

    def get(self, kind: str, name: Any, field: str) -> Entry:
        if not isinstance(name, str) or name not in self.entries[kind]:
            allowed = ", ".join(sorted(self.entries[kind])) or "(none installed)"
            if self.broken:  # perhaps the broken plugin's: a plugin's fault, named, not the user's input
                raise PluginError(f"{field}: unknown {NOUN[kind]} {name!r}; installed: {allowed}; left out: "
                                  + "; ".join(self.broken.values()))
            raise InputError(field, f"unknown {NOUN[kind]} {name!r}; installed: {allowed}")
        return self.entries[kind][name]

    def names(self, kind: str) -> list[str]:
        return sorted(self.entries[kind])

    def create(self, kind: str, name: str, where: str, options: dict | None = None, *args, given: dict | None = None):
        """Build plugin `name` of `kind` from a case-file table `where`; a bad name or option names its field.

        The one check of a case's options against the plugin's declared `Options`: names and types here,
        value ranges in `Options.__post_init__` when the plugin builds them. `args` go before the options (a
        planner's registry); `given` are keyword arguments the caller sets itself (an online experiment's
        horizon, seed, ...): not the user's options, so never offered as one.
        """
        options = dict(options or {})
        given = dict(given or {})
        entry = self.get(kind, name, f"{where}.name")
        factory = entry.factory
        declared = entry.options
        names = [] if declared is None else [f.name for f in dataclasses.fields(declared)]
        allowed_names = [k for k in names if k not in given]
        for key in options:
            if key not in allowed_names:
                allowed = ", ".join(allowed_names) or "none"
                undeclared = " (it declares no Options)" if declared is None and kind in TAKES_OPTIONS else ""
                raise InputError(f"{where}.{key}", f"unknown option of {NOUN[kind]} '{name}'{undeclared}; "
                                 f"allowed: {allowed}")
        if declared is not None:
            check_options(declared, options, where)
        return factory(*args, **options, **given)

    def criterion(self, name: str, field: str = "design.criterion"):
        """The criterion plugin `name`, built; an unknown name is an InputError naming `field`."""
        return self.get("criteria", name, field).factory()

    def criteria(self) -> dict:
        """Every installed criterion, built: {name: Criterion}."""
        return {name: self.criterion(name, "criteria") for name in self.names("criteria")}


def discover(extra: dict[str, Any] | None = None, strict: bool = True) -> Registry:
    """Load every plugin of the entry-point group and collect what it provides.

    `extra` registers more plugins by name (modules or objects with hook
    implementations), e.g. one being written in a notebook, before packaging it.
    `strict`: an entry point that fails to load or breaks a hook contract raises `PluginError`; otherwise it
    is left out, its reason kept in `Registry.broken`.
    """
    manager = pluggy.PluginManager(GROUP)
    packages: dict[str, str] = {}
    broken: dict[str, str] = {}
    manager.add_hookspecs(hookspecs)
    # Our own loop instead of load_setuptools_entrypoints: it can name the
    # entry point whose import fails.
    for ep in entry_points(group=GROUP):
        if manager.get_plugin(ep.name) is not None:
            continue
        try:
            _register(manager, ep)
        except PluginError as exc:
            if strict:
                raise
            broken[ep.name] = str(exc)
            continue
        packages[ep.name] = f"{ep.dist.name} {ep.dist.version}" if ep.dist else "?"
    for name, plugin in (extra or {}).items():
        try:
            manager.register(plugin, name=name)
        except (pluggy.PluginValidationError, ValueError) as exc:
            raise PluginError(f"plugin '{name}' breaks a hook contract: {_one_line(exc)}") from exc
        packages[name] = "(registered in this process)"
    return Registry(manager, packages, broken)


def _register(manager: pluggy.PluginManager, ep) -> None:
    """Import entry point `ep` and register it; PluginError naming it (and nothing registered) if it fails."""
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
        manager.unregister(plugin)
        raise PluginError(f"plugin {origin} implements unknown hook(s) {', '.join(unknown)}; "
                          f"known hooks: {', '.join(_hook_names())}")


def _one_line(exc: Exception) -> str:
    return "; ".join(line.strip() for line in str(exc).splitlines() if line.strip())


def _hook_names() -> list[str]:
    return sorted(name for name in dir(hookspecs) if name.startswith("oed_"))


@functools.lru_cache(maxsize=1)
def default_registry() -> Registry:
    """The registry of every installed plugin, built on first use (the command line's and `oed.api`'s). A
    plugin that fails to load is left out with one warning: only what asks for it fails (`Registry.get`)."""
    registry = discover(strict=False)
    for message in registry.broken.values():
        log.warning(f"{message}; left out (only what uses it fails)")
    return registry
