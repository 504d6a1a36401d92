"""Solve Pyomo NLPs (including discretized pyomo.dae models) with Ipopt.

Main route (``solver='casadi-ipopt'``)::

    Pyomo NL writer  ->  casadi.NlpBuilder().import_nl()  ->  casadi.nlpsol('ipopt')

Why: there is no pip-installable Ipopt *executable* (the AMPL ``ipopt``
binary Pyomo's ``SolverFactory('ipopt')`` needs), but the CasADi wheel ships
Ipopt with MUMPS.  Going through the NL file reuses Pyomo's own, well tested
expression compiler; CasADi rebuilds the expressions, and ``expand=True``
turns its MX graph into SX, which makes function and derivative evaluation
much faster.

Column/row order is the NL writer's: ``NLWriterInfo.variables`` is the list
of Pyomo variables in NL column order, so ``x_opt[i]`` belongs to
``info.variables[i]``.  Fixed variables are not written (they keep their
value).  Linear presolve is *off* by default so that every free Pyomo
variable is a column and its initial value reaches Ipopt unchanged (the
presolve averages initial values of merged variables); when it is enabled
through ``writer_config``, the eliminated variables are recomputed from
``info.eliminated_vars``.  ``scaling_factor`` suffixes are honoured and
undone with ``info.scaling``.

Limits of CasADi's NL importer: no if-then-else (``Expr_if``), no
``atanh``/``asinh``/``acosh``, no external functions, no suffix (``S``)
segments and only one objective.  Export suffixes are therefore hidden
from the writer (``scaling_factor`` and ``dual`` are still used).

The fallback ``solver='ipopt'`` uses a real Ipopt executable via Pyomo when
one is on the PATH.
"""

from __future__ import annotations

import math
import os
import re
import tempfile
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field

import pyomo.environ as pyo
from pyomo.common.errors import InfeasibleConstraintException
from pyomo.repn.plugins.nl_writer import NLWriter

from oed.errors import SolverError

__all__ = [
    'SolveResult',
    'solve_casadi_ipopt',
    'solve_ipopt_executable',
    'available_solvers',
    'solve',
]


@dataclass
class SolveResult:
    """Outcome of one NLP solve.

    ``status`` is Ipopt's return status name (e.g. ``'Solve_Succeeded'``);
    ``optimal`` is True only for ``'Solve_Succeeded'``.  ``objective`` is in
    the sense of the Pyomo objective (a maximum stays a maximum).
    ``n_variables``/``n_constraints`` count what Ipopt saw.  ``timings`` holds
    seconds for ``'nl_write'``, ``'casadi_build'`` and ``'ipopt'``.
    """

    solver: str
    status: str
    optimal: bool
    iterations: int
    objective: float
    n_variables: int
    n_constraints: int
    timings: dict = field(default_factory=dict)


def _single_active_objective(model):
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


def _check_dae_discretized(model):
    from pyomo.dae import ContinuousSet, DerivativeVar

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
def _hide_export_suffixes(model):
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


def _objective_value(obj, fallback):
    val = pyo.value(obj, exception=False)
    return float(fallback if val is None else val)


def _load_eliminated(info):
    # Order matters: each expression only uses columns or earlier entries.
    for var, expr in info.eliminated_vars:
        var.set_value(pyo.value(expr), skip_validation=True)


def _ipopt_opts(options, tee):
    opts = {} if tee else {'print_level': 0, 'sb': 'yes'}
    for key, val in (options or {}).items():
        opts[key[6:] if key.startswith('ipopt.') else key] = val
    return opts


class CasadiIpopt:
    """An NLP built once from a Pyomo model, solvable from many starting points.

    The NL file is written and imported, and the Ipopt function (expanded to
    SX) is built, at construction; `solve()` starts from the model's current
    variable values, so a multi-start pays for the build once. The model's
    structure must not change in between (values may).
    """

    def __init__(self, model, *, options=None, tee=False, writer_config=None):
        import casadi as ca

        self.model = model
        self.objective = _single_active_objective(model)
        _check_dae_discretized(model)
        self.tee = tee
        wcfg = {'linear_presolve': False, **(writer_config or {})}
        wcfg['symbolic_solver_labels'] = False  # NL comments break the importer
        self.timings = {}
        self.infeasible = False
        self.solver = None
        with tempfile.TemporaryDirectory(prefix='oed_nl_') as tmp:
            nl_path = os.path.join(tmp, 'model.nl')
            t0 = time.perf_counter()
            try:
                with _hide_export_suffixes(model), open(nl_path, 'w', newline='\n', encoding='utf-8') as f:
                    self.info = NLWriter().write(model, f, **wcfg)
            except InfeasibleConstraintException:
                # Presolve / trivial-constraint check proved infeasibility.
                self.infeasible = True
                self.timings.update(nl_write=time.perf_counter() - t0, casadi_build=0.0)
                return
            self.timings['nl_write'] = time.perf_counter() - t0
            if self.info.external_function_libraries:
                raise RuntimeError("ExternalFunctions are not supported by casadi import_nl")
            if not self.info.variables:  # everything fixed or presolved away
                self.timings['casadi_build'] = 0.0
                return
            t0 = time.perf_counter()
            nlp = ca.NlpBuilder()
            try:
                nlp.import_nl(nl_path, {})
            except RuntimeError as err:
                raise RuntimeError(
                    "casadi import_nl cannot read this model (unsupported: Expr_if, "
                    f"atanh/asinh/acosh, logical constraints ...): {err}"
                ) from err
        if any(nlp.discrete):
            warnings.warn("Ipopt ignores integrality: discrete variables are relaxed")
        x = ca.vertcat(*nlp.x)
        g = ca.vertcat(*nlp.g) if nlp.g else ca.MX(0, 1)
        self.solver = ca.nlpsol('solver', 'ipopt', {'x': x, 'f': nlp.f, 'g': g}, {
            'expand': True,
            'print_time': bool(tee),
            'error_on_fail': False,  # report failures through the status instead
            'ipopt': _ipopt_opts(options, tee),
        })
        self.bounds = dict(lbx=nlp.x_lb, ubx=nlp.x_ub, lbg=nlp.g_lb, ubg=nlp.g_ub)
        self.timings['casadi_build'] = time.perf_counter() - t0

    def solve(self) -> SolveResult:
        info, obj = getattr(self, 'info', None), self.objective
        if self.infeasible:
            return SolveResult('casadi-ipopt', 'Infeasible_Problem_Detected', False, 0, math.nan, 0, 0,
                               {**self.timings, 'ipopt': 0.0})
        if self.solver is None:
            _load_eliminated(info)
            return SolveResult('casadi-ipopt', 'Solve_Succeeded', True, 0, _objective_value(obj, math.nan), 0,
                               len(info.constraints), {**self.timings, 'ipopt': 0.0})
        scale = info.scaling.variables if info.scaling else [1.0] * len(info.variables)
        x0 = [(0.0 if v.value is None else float(v.value)) * s for v, s in zip(info.variables, scale)]
        t0 = time.perf_counter()
        sol = self.solver(x0=x0, **self.bounds)
        timings = {**self.timings, 'ipopt': time.perf_counter() - t0}
        stats = self.solver.stats()

        xs = sol['x'].full().ravel()
        for var, val, s in zip(info.variables, xs, scale):
            var.set_value(float(val) / s, skip_validation=True)
        _load_eliminated(info)

        # CasADi minimizes sign*f; undo the sign and any objective scaling for
        # the fallback used when Pyomo cannot evaluate the objective.
        sign = -1.0 if obj.sense == pyo.maximize else 1.0
        oscale = info.scaling.objectives[0] if info.scaling else 1.0
        status = stats.get('return_status', 'Unknown')
        return SolveResult(
            solver='casadi-ipopt',
            status=status,
            optimal=status == 'Solve_Succeeded',
            iterations=int(stats.get('iter_count', -1)),
            objective=_objective_value(obj, sign * float(sol['f']) / oscale),
            n_variables=len(info.variables),
            n_constraints=len(info.constraints),
            timings=timings,
        )


def solve_casadi_ipopt(model, *, options=None, tee=False, writer_config=None):
    """Solve ``model`` with CasADi's Ipopt and load the primal solution.

    ``options`` are Ipopt options (``{'max_iter': 500, 'tol': 1e-8}``; an
    ``'ipopt.'`` prefix is accepted).  ``tee=False`` silences Ipopt and
    CasADi.  ``writer_config`` overrides NL writer options, e.g.
    ``{'linear_presolve': True}``.  The final iterate is loaded into the
    model even when Ipopt did not converge (useful for diagnosis / warm
    starts); check ``result.optimal``.
    """
    return CasadiIpopt(model, options=options, tee=tee, writer_config=writer_config).solve()


class IpoptExecutable:
    """The same interface over an ipopt executable (each solve writes the model anew)."""

    def __init__(self, model, *, options=None, tee=False):
        self.model, self.options, self.tee = model, options, tee

    @staticmethod
    def unavailable_reason() -> str | None:
        """Why this solver cannot run here (None when it can)."""
        if pyo.SolverFactory('ipopt').available(exception_flag=False):
            return None
        return "no ipopt executable found on the PATH (the default casadi-ipopt needs none)"

    def solve(self) -> SolveResult:
        return solve_ipopt_executable(self.model, options=self.options, tee=self.tee)


# Ipopt's AMPL messages (sol file) -> ApplicationReturnStatus names.
_MESSAGE_STATUS = [
    ('optimal solution found', 'Solve_Succeeded'),
    ('acceptable level', 'Solved_To_Acceptable_Level'),
    ('infeasible', 'Infeasible_Problem_Detected'),
    ('maximum number of iterations', 'Maximum_Iterations_Exceeded'),
    ('cpu time', 'Maximum_CpuTime_Exceeded'),
    ('wallclock', 'Maximum_WallTime_Exceeded'),
    ('too small', 'Search_Direction_Becomes_Too_Small'),
    ('diverging', 'Diverging_Iterates'),
    ('requested by user', 'User_Requested_Stop'),
    ('feasible point for square problem', 'Feasible_Point_Found'),
    ('restoration phase failed', 'Restoration_Failed'),
    ('error in step computation', 'Error_In_Step_Computation'),
    ('invalid number', 'Invalid_Number_Detected'),
    ('degrees of freedom', 'Not_Enough_Degrees_Of_Freedom'),
]
_TC_STATUS = {
    'optimal': 'Solve_Succeeded',
    'locallyOptimal': 'Solve_Succeeded',
    'maxIterations': 'Maximum_Iterations_Exceeded',
    'maxTimeLimit': 'Maximum_CpuTime_Exceeded',
    'infeasible': 'Infeasible_Problem_Detected',
    'locallyInfeasible': 'Infeasible_Problem_Detected',
    'unbounded': 'Diverging_Iterates',
    'userInterrupt': 'User_Requested_Stop',
}


def _status_from_pyomo(message, termination_condition):
    msg = (message or '').lower()
    for key, status in _MESSAGE_STATUS:
        if key in msg:
            return status
    tc = str(getattr(termination_condition, 'name', termination_condition))
    return _TC_STATUS.get(tc, tc)


def _iterations_from_log(log):
    m = re.search(r'Number of Iterations\.*:\s*(\d+)', log or '')
    return int(m.group(1)) if m else -1


def solve_ipopt_executable(model, *, options=None, tee=False):
    """Solve with an Ipopt executable through ``SolverFactory('ipopt')``."""
    obj = _single_active_objective(model)
    _check_dae_discretized(model)
    opt = pyo.SolverFactory('ipopt')
    if not opt.available(exception_flag=False):
        raise SolverError("no ipopt executable found on the PATH")
    opt.options.update(options or {})
    t0 = time.perf_counter()
    results = opt.solve(model, tee=tee, load_solutions=False)
    elapsed = time.perf_counter() - t0
    if len(results.solution) > 0:
        # load_from() would warn or raise for non-optimal results.
        sol_status = results.solver.status
        results.solver.status = pyo.SolverStatus.ok
        model.solutions.load_from(results)
        results.solver.status = sol_status
    status = _status_from_pyomo(results.solver.message,
                                results.solver.termination_condition)
    return SolveResult(
        solver='ipopt',
        status=status,
        optimal=status == 'Solve_Succeeded',
        iterations=_iterations_from_log(getattr(opt, '_log', '')),
        objective=_objective_value(obj, math.nan),
        n_variables=int(results.problem.number_of_variables or 0),
        n_constraints=int(results.problem.number_of_constraints or 0),
        # The executable route does writing and solving in one call.
        timings={'nl_write': 0.0, 'casadi_build': 0.0, 'ipopt': elapsed},
    )


def available_solvers():
    """Which backends can run here: {'casadi-ipopt': bool, 'ipopt': bool}."""
    try:
        import casadi

        has_casadi = casadi.has_nlpsol('ipopt')
    except ImportError:
        has_casadi = False
    try:
        has_exe = bool(pyo.SolverFactory('ipopt').available(exception_flag=False))
    except Exception:
        has_exe = False
    return {'casadi-ipopt': bool(has_casadi), 'ipopt': has_exe}


_SOLVERS = {'casadi-ipopt': solve_casadi_ipopt, 'ipopt': solve_ipopt_executable}


def solve(model, solver='casadi-ipopt', **kw):
    """Dispatch to a backend by name: 'casadi-ipopt' (default) or 'ipopt'."""
    try:
        fn = _SOLVERS[solver]
    except KeyError:
        raise ValueError(
            f"unknown solver {solver!r}; allowed: {', '.join(map(repr, _SOLVERS))}"
        ) from None
    return fn(model, **kw)
