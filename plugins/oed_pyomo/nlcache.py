"""Reuse of built NLPs: an NLP of the same structure, built before in this process or kept in the user cache, is
adopted by a new `oed_pyomo.nlsolve.CasadiIpopt` after a check against its model (`NLPCache`)."""

from __future__ import annotations

import logging
import os
import sys
import tempfile
import time

import numpy as np

from oed.io import cache
from oed_pyomo import nlmodel
from oed_pyomo.nlmodel import pyo


def has_scaling(model) -> bool:
    return any(s.local_name == 'scaling_factor'
               for s in model.component_objects(pyo.Suffix, active=True, descend_into=True))


def _ref(data) -> list:
    """A component's data as [its component's name in the model, its index]: JSON, found again by `_deref`."""
    index = data.index()
    return [data.parent_component().name, list(index) if isinstance(index, tuple) else index]


def _deref(model, ref):
    name, index = ref
    component = model.find_component(name)
    if component is None:
        raise KeyError(name)
    return component[tuple(index) if isinstance(index, list) else index]


def _parameter_runs(parameters) -> list:
    """The parameters' components in order, run-length coded: [[name, count], ...]."""
    runs = []
    for v in parameters:
        name = v.parent_component().name
        if runs and runs[-1][0] == name:
            runs[-1][1] += 1
        else:
            runs.append([name, 1])
    return runs


class _Built:
    """A built NLP that may serve another `CasadiIpopt` of the same structure: its Ipopt functions and columns."""

    def __init__(self, solver, layout: dict, g_bounds: dict):
        self.solver, self.layout, self.g_bounds = solver, layout, g_bounds
        self.warm_solver = None


class NLPCache:
    """NLPs already built, found by their structure's key: in this process (the CasADi functions, so that a
    study's tasks on one worker build each structure once) and in the user cache folder (`oed.io.cache`: the NL
    file and its columns, which saves writing the NL file; CasADi's own serialization of this NLP's expanded
    derivatives is larger and slower to read than a rebuild).

    The key is the caller's description of what the structure depends on, the model's components and their
    sizes, the values of its fixed variables (written into the NL file as numbers), the options and the
    versions of this code, CasADi and Pyomo. And every reuse is checked: at a random point (the parameters at
    the model's values) the cached objective and a dozen random rows of every constraint component must equal
    the model's own to 1e-9 relative, or the entry is dropped and the NLP built anew (`CasadiIpopt.cache`
    says which happened).
    """

    KIND = 'nlp'
    IN_MEMORY = 2  # structures kept in this process (their derivative functions take 100-300 MB each)
    TOLERANCE = 1e-9
    ROWS_PER_COMPONENT = 12
    built: dict = {}

    @staticmethod
    def key(nlp, description, writer_config) -> str:
        import casadi  # deferred, with Pyomo: loading this solver must not import them
        import pyomo.version

        model = nlp.model
        kinds = (pyo.Var, pyo.Constraint, pyo.Objective, pyo.Expression)
        components = [[c.name, c.ctype.__name__, len(c)]
                      for c in model.component_objects(kinds, active=True, descend_into=True)]
        fixed = [[_ref(v), v.value] for v in model.component_data_objects(pyo.Var, descend_into=True) if v.fixed]
        return cache.key({'description': description, 'components': components, 'fixed': fixed,
                          'parameters': _parameter_runs(nlp.parameters), 'sense': int(nlp.objective.sense),
                          'writer': writer_config, 'ipopt': nlp._ipopt_options, 'nlpsol': nlp._nlpsol_options,
                          'casadi': casadi.__version__, 'pyomo': pyomo.version.version,
                          'code': cache.source_digest(sys.modules[__name__], nlmodel, sys.modules[type(nlp).__module__])})

    @classmethod
    def reuse(cls, nlp) -> bool:
        """Adopt a cached NLP of `nlp`'s structure (True), or leave `nlp` to build its own (False)."""
        t0 = time.perf_counter()
        entry, where = cls.built.get(nlp.cache_key), 'memory'
        if entry is None:
            entry, where = cls._from_disk(nlp), 'disk'
        if entry is None:
            return False
        build = time.perf_counter() - t0
        t0 = time.perf_counter()
        try:
            cls._adopt(nlp, entry)
            reason = cls._mismatch(nlp)
        except (KeyError, IndexError, TypeError, ValueError, ZeroDivisionError, OverflowError) as exc:
            reason = f"its columns do not fit the model ({type(exc).__name__}: {exc})"
        if reason is not None:
            logging.getLogger('oed').info(f"NLP cache: the entry for this structure is not used ({reason}); "
                                          "building anew")
            cls.built.pop(nlp.cache_key, None)
            cache.discard(cls.KIND, nlp.cache_key)
            nlp.solver, nlp.decision_variables, nlp.unused_parameters = None, [], []
            return False
        cls._remember(nlp.cache_key, entry)
        nlp._built, nlp.cache = entry, where
        nlp.timings.update(nl_write=0.0, casadi_build=build, cache_check=time.perf_counter() - t0)
        return True

    @classmethod
    def _remember(cls, key, entry) -> None:
        cls.built.pop(key, None)
        cls.built[key] = entry
        while len(cls.built) > cls.IN_MEMORY:
            cls.built.pop(next(iter(cls.built)))

    @classmethod
    def store(cls, nlp, nl_path, param_cols, decision_cols) -> None:
        """Keep the NLP just built: in this process, and its NL file and columns on disk."""
        layout = {'decision': [_ref(v) for v in nlp.decision_variables],
                  'rows': [_ref(c) for c in nlp.info.constraints],
                  'param_cols': param_cols, 'decision_cols': decision_cols,
                  'used': np.flatnonzero(nlp._parameter_used).tolist(), 'n_parameters': len(nlp.parameters)}
        entry = _Built(nlp.solver, layout, nlp._g_bounds)
        cls._remember(nlp.cache_key, entry)
        nlp._built = entry
        with open(nl_path, 'rb') as f:
            cache.store(cls.KIND, nlp.cache_key, f.read(), layout=layout, model=nlp.model.name)

    @classmethod
    def _from_disk(cls, nlp):
        stored = cache.load(cls.KIND, nlp.cache_key)
        if stored is None:
            return None
        layout = stored.meta.get('layout')
        if not isinstance(layout, dict) or layout.get('n_parameters') != len(nlp.parameters):
            cache.discard(cls.KIND, nlp.cache_key)
            return None
        with tempfile.TemporaryDirectory(prefix='oed_nl_') as tmp:
            nl_path = os.path.join(tmp, 'model.nl')
            with open(nl_path, 'wb') as f:
                f.write(stored.payload)
            try:
                nlp._build(nl_path, layout['param_cols'], layout['decision_cols'], check_rows=False)
            except (RuntimeError, KeyError, IndexError, TypeError) as exc:
                logging.getLogger('oed').info(f"NLP cache: the stored NL file does not import ({exc}); building anew")
                cache.discard(cls.KIND, nlp.cache_key)
                nlp.solver = None
                return None
        return _Built(nlp.solver, layout, nlp._g_bounds)

    @staticmethod
    def _adopt(nlp, entry) -> None:
        layout, model = entry.layout, nlp.model
        nlp.solver, nlp._g_bounds = entry.solver, entry.g_bounds
        nlp.decision_variables = [_deref(model, ref) for ref in layout['decision']]
        nlp._rows = [_deref(model, ref) for ref in layout['rows']]
        nlp._n_rows = len(nlp._rows)
        used = np.zeros(len(nlp.parameters), dtype=bool)
        used[layout['used']] = True
        nlp._parameter_used = used
        nlp.unused_parameters = [v for v, u in zip(nlp.parameters, used) if not u]
        nlp._decision_scale = np.ones(len(nlp.decision_variables))
        nlp._parameter_scale = np.ones(int(used.sum()))

    @classmethod
    def _mismatch(cls, nlp) -> str | None:
        """None if the cached f and g equal the model's at a random point (the parameters at their values)."""
        variables, rows = nlp.decision_variables, nlp._rows
        params = {id(v) for v in nlp.parameters}
        if any(v.fixed or id(v) in params for v in variables):
            return "a column is fixed or a parameter in this model"
        if len(rows) != len(nlp._g_bounds['lbg']) or nlp.solver.size1_in(0) != len(variables):
            return "its sizes differ from the model's"
        rng = np.random.default_rng(0)
        x = rng.uniform(0.25, 0.75, len(variables))
        p = nlp._params.values()[nlp._parameter_used]
        f_cached, g_cached = (np.asarray(out, dtype=float).ravel() for out in nlp.solver.oracle()(x, p))
        checked = cls._sample_rows(rows, rng)
        saved = [v.value for v in variables]
        try:
            for v, value in zip(variables, x.tolist()):
                v.set_value(value, skip_validation=True)
            f_model = pyo.value(nlp.objective.expr)
            own = np.array([pyo.value(rows[i].body) for i in checked])
            shift_own = np.array([pyo.value(rows[i].lower if rows[i].has_lb() else rows[i].upper) for i in checked])
        finally:
            for v, value in zip(variables, saved):
                v.set_value(value, skip_validation=True)
        sign = -1.0 if nlp.objective.sense == pyo.maximize else 1.0
        if not abs(float(f_cached[0]) - sign * f_model) <= cls.TOLERANCE * (1 + abs(f_model)):
            return f"its objective is {float(f_cached[0]):.12g} where the model's is {f_model:.12g}"
        lbg, ubg = nlp._g_bounds['lbg'][checked], nlp._g_bounds['ubg'][checked]
        cached = g_cached[checked] - np.where(np.isfinite(lbg), lbg, ubg)
        bad = np.flatnonzero(~(np.abs(cached - (own - shift_own))
                               <= cls.TOLERANCE * (1 + np.abs(own) + np.abs(shift_own))))
        if bad.size:
            i = checked[bad[0]]
            return f"{bad.size} of {len(checked)} rows checked differ, e.g. '{rows[i].name}'"
        return None

    @classmethod
    def _sample_rows(cls, rows, rng) -> np.ndarray:
        """Up to ROWS_PER_COMPONENT random rows of every constraint component (Pyomo evaluates about 1000 rows a
        second here, the NLP has thousands): each family of rows is checked, at a small cost."""
        families: dict = {}
        for i, con in enumerate(rows):
            families.setdefault(id(con.parent_component()), []).append(i)
        picked = [rng.choice(members, min(cls.ROWS_PER_COMPONENT, len(members)), replace=False)
                  for members in families.values()]
        return np.sort(np.concatenate(picked)) if picked else np.zeros(0, dtype=int)
