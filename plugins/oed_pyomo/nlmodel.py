"""What the NL route reads of a Pyomo model before and after a solve: its one objective, a discretized pyomo.dae
model, the export suffixes the NL importer cannot read, the NLP parameters (VarData with lb = ub) and their
values, and the checks of numbers handed to Ipopt (`oed_pyomo.nlsolve` builds and solves the NLP from them).
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Mapping
from contextlib import contextmanager

import numpy as np

from oed.errors import InputError


class LazyModule:
    """A module imported on first attribute access: loading this solver (a case's planner is built before any
    work) must not import Pyomo (about 1 s) when the planner is never set up."""

    def __init__(self, name: str):
        self._name = name

    def __getattr__(self, attribute):
        return getattr(importlib.import_module(self._name), attribute)


def require(*packages: str) -> None:
    """ModuleNotFoundError for the first of `packages` that is not installed, found without importing it: the
    registry reports it as this solver's missing package (`oed.plugins.Entry.factory`) before any work."""
    for name in packages:
        try:
            found = importlib.util.find_spec(name) is not None
        except ValueError:  # in sys.modules as None: blocked
            found = False
        if not found:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)




pyo = LazyModule("pyomo.environ")  # `oed_pyomo.nlsolve` requires Pyomo (and CasADi) when it is loaded


def single_active_objective(model):
    objs = list(model.component_data_objects(pyo.Objective, active=True))
    if not objs:
        raise RuntimeError(f"model '{model.name}' has no active objective")
    if len(objs) > 1:
        # CasADi's importer would silently add all objectives together.
        raise RuntimeError(
            f"model '{model.name}' has {len(objs)} active objectives; "
            "exactly one is supported"
        )
    return objs[0]


def check_dae_discretized(model):
    from pyomo.dae import ContinuousSet, DerivativeVar  # deferred (all Pyomo imports here): only an NLP needs it

    if next(model.component_data_objects(DerivativeVar), None) is None:
        return
    for cs in model.component_objects(ContinuousSet):
        if not cs.get_discretization_info():
            # Otherwise derivatives would be written as free variables.
            raise RuntimeError(
                f"ContinuousSet '{cs.name}' is not discretized; apply "
                "dae.collocation or dae.finite_difference first"
            )


@contextmanager
def hidden_export_suffixes(model):
    """The NL importer rejects S segments, so hide suffixes that would emit them."""
    hidden = [
        s
        for s in model.component_objects(pyo.Suffix, active=True)
        if s.export_enabled() and s.local_name not in ('scaling_factor', 'dual')
    ]
    for s in hidden:
        s.deactivate()
    try:
        yield
    finally:
        for s in hidden:
            s.activate()


def objective_value(obj, fallback):
    val = pyo.value(obj, exception=False)
    return float(fallback if val is None else val)


def load_eliminated(info):
    # Order matters: each expression only uses columns or earlier entries.
    for var, expr in (info.eliminated_vars if info is not None else ()):
        var.set_value(pyo.value(expr), skip_validation=True)


class Parameters:
    """The NLP parameters: Pyomo VarData in the order given, and their values for a solve."""

    def __init__(self, parameters, model):
        from pyomo.core.base.var import VarData  # deferred: only an NLP needs Pyomo

        self.vars, seen = [], set()
        for k, obj in enumerate(parameters):
            if getattr(obj, 'ctype', None) is not pyo.Var:
                raise InputError('parameters', f"entry {k} ({obj!r}) is not a Pyomo Var or VarData")
            datas = list(obj.values()) if obj.is_indexed() else [obj]
            if datas and obj.model() is not model:  # one look per component
                raise InputError('parameters', f"'{obj.name}' belongs to another model than '{model.name}'")
            for v in datas:
                if not isinstance(v, VarData):
                    raise InputError('parameters', f"entry {k} ({obj!r}) is not a Pyomo Var or VarData")
                if v.fixed:
                    raise InputError('parameters', f"'{v.name}' is fixed, and the NL writer does not write fixed "
                                     "variables: declare a parameter with lb = ub (setlb, setub) instead of fix()")
                if id(v) in seen:
                    raise InputError('parameters', f"'{v.name}' is given twice")
                seen.add(id(v))
                self.vars.append(v)
        self.position = {id(v): i for i, v in enumerate(self.vars)}

    def __len__(self):
        return len(self.vars)

    def values(self, given=None):
        """Values in the order given: the model's, overridden by `given` (a mapping VarData -> value, or all values).

        Values passed in are stored in the model as value = lb = ub, so that it
        stays a plain description of the problem solved.
        """
        if given is None:
            vals, changed = np.array([v.value for v in self.vars], dtype=float), ()  # None -> nan
        elif isinstance(given, Mapping):
            vals = np.array([v.value for v in self.vars], dtype=float)
            changed = []
            for key, val in given.items():
                i = self.position.get(id(key))
                if i is None:
                    raise InputError('parameter_values', f"{getattr(key, 'name', key)!r} is not one of the parameters")
                try:
                    vals[i] = val
                except (TypeError, ValueError):
                    raise InputError('parameter_values', f"'{key.name}' must be a number, got {val!r}") from None
                changed.append(i)
        else:
            try:
                vals = np.array(given, dtype=float)
            except (TypeError, ValueError):
                raise InputError('parameter_values', "must be a mapping VarData -> value or "
                                 f"{len(self)} numbers, got {type(given).__name__}") from None
            if vals.shape != (len(self),):
                raise InputError('parameter_values', f"needs {len(self)} values (one per parameter, in the order "
                                 f"given), got shape {vals.shape}")
            changed = range(len(self))
        bad = np.flatnonzero(~np.isfinite(vals))
        if bad.size:
            v = self.vars[bad[0]]
            where = 'parameter_values' if bad[0] in changed else 'parameters'
            raise InputError(where, f"'{v.name}' needs a finite value, got {v.value if where == 'parameters' else vals[bad[0]]}")
        for i in changed:
            v, x = self.vars[i], float(vals[i])
            v.set_value(x, skip_validation=True)
            v.setlb(x)
            v.setub(x)
        return vals


@contextmanager
def bounds_lifted(variables):
    """Variables without bounds for a while: the linear presolve substitutes any lb = ub variable by a constant."""
    saved = [(v, v.lower, v.upper) for v in variables]
    for v, _, _ in saved:
        v.setlb(None)
        v.setub(None)
    try:
        yield
    finally:
        for v, lb, ub in saved:
            v.lower, v.upper = lb, ub


def as_column(values, n, where):
    try:
        arr = np.asarray(values, dtype=float).ravel()
    except (TypeError, ValueError):
        raise InputError(where, f"must be {n} numbers, got {type(values).__name__}") from None
    if arr.size != n or not np.all(np.isfinite(arr)):
        raise InputError(where, f"needs {n} finite values, got {arr.size}"
                         + ("" if arr.size != n else " with non-finite entries"))
    return arr

