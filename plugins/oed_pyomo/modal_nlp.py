"""The rows and start values of the modal NLP (`oed_pyomo.modal.PyomoModalPlanner`, module docstring there).

`ModalNLP` is the part of that planner that writes the field into the Pyomo model: the designed actuators' source
coordinates s(a) (their Chebyshev fits), the collocated balanced states W or modal states Y, G with the sensors
reading them, and the start values of these states along guessed paths. It reads what the planner's `build` set:
the reduced model `modal`, `response` (balanced), the scales `c_w` or `c_y`, `c_g`, the known forcing, the fits
`source_fits` and `mode_fit`, the given sensors' modes, and the collocation times `tau`, `times`.
"""

from __future__ import annotations

import numpy as np

from oed.core.geometry import Path, Window
from oed.core.problem import DesignProblem
from oed_pyomo.regions import region_constraint
from oed_pyomo.trajectory import apply_trajectory_guess, bound_vehicles, dynamics_constraint, fim_constraint


class ModalNLP:
    """The modal NLP's rows (`constrain`) and start values (`apply_guess`, from `field_guess`); a mixin of
    `PyomoModalPlanner`."""

    def constrain(self, model, problem: DesignProblem, window: Window) -> None:
        """Bounds, dynamics, the field (`constrain_balanced` or `constrain_modal`), FIM states, separations."""
        import pyomo.environ as pyo  # deferred: only an NLP needs Pyomo

        vehicles = problem.designed
        pos = list(vehicles[0].dynamics.position_indices)
        later = [t for t in model.t if t != 0.0]
        self.k_of = {t: k for k, t in enumerate(self.tau)}
        duration = float(window.duration)
        model.scale = pyo.Var(initialize=1.0)
        model.prior = pyo.Var(model.R, initialize=0.0)

        bound_vehicles(model, vehicles)  # each vehicle its own region and control bounds
        for n in model.N:
            for i in model.P:
                model.g[n, i, 0.0].fix(0.0)
        self.designed_index = {v.name: j for j, v in enumerate(vehicles)}
        source = self.source_expressions(model, pos)
        if self.formulation == "balanced":
            self.constrain_balanced(model, source, duration)
        else:
            self.constrain_modal(model, source, pos, duration)

        model.dynamics = dynamics_constraint(model, vehicles, duration)
        model.fim_states = fim_constraint(model, [v.sigma for v in self.sensor_vehicles], duration)  # eq. 35

        # keep-out discs and minimum distances at the collocation points (the polish keeps them exactly)
        if problem.keep_out:
            discs = range(len(problem.keep_out))
            model.keep_out = pyo.Constraint(model.J, discs, later, rule=lambda mdl, j, d, t: sum(
                (mdl.s[j, k, t] - problem.keep_out[d][0][i]) ** 2 for i, k in enumerate(pos))
                >= problem.keep_out[d][1] ** 2)
        self.region_rows = region_constraint(model, vehicles, self.tau, duration, self.options.region_margin)
        pairs = [(a, b, radius, None) if isinstance(b, int) else (a, None, radius, b.path.position(self.times))
                 for a, b, radius, _ in problem.separations()]
        if pairs:
            def distance_rule(mdl, p, t):
                a, b, radius, other = pairs[p]
                if b is not None:
                    return sum((mdl.s[a, k, t] - mdl.s[b, k, t]) ** 2 for k in pos) >= radius**2
                at = other[self.k_of[t]]
                return sum((mdl.s[a, k, t] - float(at[i])) ** 2 for i, k in enumerate(pos)) >= radius**2

            model.distance = pyo.Constraint(range(len(pairs)), model.t, rule=distance_rule)

    def source_expressions(self, model, pos):
        """source(j, t): the list of the kept source coordinates of designed actuator j at collocation time t."""
        import pyomo.environ as pyo  # deferred: only an NLP needs Pyomo

        actuators = [self.designed_index[v.name] for v in self.actuator_vehicles if v.designed]
        self.designed_actuators = actuators
        fits = {self.designed_index[v.name]: self.source_fits[v.name] for v in self.actuator_vehicles if v.designed}
        model.source_xi = pyo.Expression(actuators, [0, 1], model.t,
                                         rule=lambda mdl, j, a, t: fits[j].reference(mdl.s[j, pos[a], t], a))
        mode_cache, source_cache = {}, {}

        def mode_rule(mdl, j, t, q):
            if (j, t) not in mode_cache:
                mode_cache[j, t] = fits[j].mode_expressions(mdl.source_xi[j, 0, t], 0)
            return mode_cache[j, t][q]

        model.source_modes = pyo.Expression([(j, t, q) for j in actuators for t in model.t for q in range(fits[j].rank)],
                                            rule=mode_rule)

        def source(j, t):
            if (j, t) not in source_cache:
                modes = [model.source_modes[j, t, q] for q in range(fits[j].rank)]
                source_cache[j, t] = fits[j].field_expressions(modes, model.source_xi[j, 1, t], 0)
            return source_cache[j, t]

        return source

    def constrain_balanced(self, model, source, duration: float) -> None:
        """The balanced states W = w / c_w (`response.BalancedResponse`), collocated, and the given sensors' readings."""
        import pyomo.environ as pyo  # deferred: only an NLP needs Pyomo

        for q in model.B:
            model.W[q, 0.0].fix(0.0)
        a, c_w = self.response.a, self.c_w
        known, actuators = self.known_forcing, self.designed_actuators
        coupling = a * c_w[None, :] / c_w[:, None]

        def state_rule(mdl, q, t):
            if t == 0.0:
                return pyo.Constraint.Skip
            forcing = float(known[self.k_of[t], q]) + sum(source(j, t)[q] for j in actuators)
            return mdl.dW[q, t] == duration * (sum(float(coupling[q, p]) * mdl.W[p, t] for p in mdl.B)
                                               + (1.0 / c_w[q]) * forcing)

        model.balanced_state = pyo.Constraint(model.B, model.t, rule=state_rule)
        readout = [rows * c_w[None, None, :] for rows in self.response.readout]  # (K, m, q) per sensor

        def reading_rule(mdl, n, i, t):
            if t == 0.0:
                return pyo.Constraint.Skip
            row = readout[n][self.k_of[t], i]
            return mdl.g[n, i, t] == sum(float(row[q]) * mdl.W[q, t] for q in mdl.B)

        model.reading = pyo.Constraint(model.N, model.P, model.t, rule=reading_rule)

    def constrain_modal(self, model, source, pos, duration: float) -> None:
        """The collocated modal states (module docstring) and the sensors reading them."""
        import pyomo.environ as pyo  # deferred: only an NLP needs Pyomo

        for r in model.M:
            model.Y[r, 0.0].fix(0.0)
            for i in model.P:
                model.G[i, r, 0.0].fix(0.0)
        lam, couplings = self.modal.eigenvalues, self.modal.couplings
        c_y, c_g = self.c_y, self.c_g
        known, actuators = self.known_forcing, self.designed_actuators
        later = [t for t in model.t if t != 0.0]

        def state_rule(mdl, r, t):
            if t == 0.0:
                return pyo.Constraint.Skip
            forcing = float(known[self.k_of[t], r]) + sum(source(j, t)[r] for j in actuators)
            return mdl.dY[r, t] == duration * (float(lam[r]) * mdl.Y[r, t] + (1.0 / c_y) * forcing)

        def sensitivity_rule(mdl, i, r, t):
            if t == 0.0:
                return pyo.Constraint.Skip
            row = couplings[i, r] * (c_y / c_g[i])
            return mdl.dG[i, r, t] == duration * (float(lam[r]) * mdl.G[i, r, t]
                                                  + sum(float(row[q]) * mdl.Y[q, t] for q in mdl.M))

        model.modal_state = pyo.Constraint(model.M, model.t, rule=state_rule)
        model.modal_sensitivity = pyo.Constraint(model.P, model.M, model.t, rule=sensitivity_rule)

        sensors = self.sensor_vehicles
        designed = {n: self.designed_index[v.name] for n, v in enumerate(sensors) if v.designed}
        if designed:
            fit = self.mode_fit
            model.sensor_xi = pyo.Expression(list(designed.values()), [0, 1], later,
                                             rule=lambda mdl, j, a, t: fit.reference(mdl.s[j, pos[a], t], a))
            mode_cache, psi_cache = {}, {}

            def mode_rule(mdl, j, t, q):
                if (j, t) not in mode_cache:
                    mode_cache[j, t] = fit.mode_expressions(mdl.sensor_xi[j, 0, t], 0)
                return mode_cache[j, t][q]

            model.sensor_modes = pyo.Expression([(j, t, q) for j in designed.values() for t in later
                                                 for q in range(fit.rank)], rule=mode_rule)

            def psi_rule(mdl, j, t, r):
                if (j, t) not in psi_cache:
                    modes = [mdl.sensor_modes[j, t, q] for q in range(fit.rank)]
                    psi_cache[j, t] = fit.field_expressions(modes, mdl.sensor_xi[j, 1, t], 0)
                return psi_cache[j, t][r]

            model.psi = pyo.Expression(list(designed.values()), later, model.M, rule=psi_rule)

        def reading_rule(mdl, n, i, t):
            if t == 0.0:
                return pyo.Constraint.Skip
            if n in designed:
                expr = sum(mdl.psi[designed[n], t, r] * mdl.G[i, r, t] for r in mdl.M)
            else:
                values = self.given_modes[sensors[n].name][self.k_of[t]]
                expr = sum(float(values[r]) * mdl.G[i, r, t] for r in mdl.M)
            return mdl.g[n, i, t] == float(c_g[i]) * expr

        model.reading = pyo.Constraint(model.N, model.P, model.t, rule=reading_rule)

    # -- guesses -------------------------------------------------------------------

    def forcing_along(self, states) -> np.ndarray:
        """The modal forcing f = V^T F (K, r) with the designed actuators at the given states' positions."""
        vehicles = self.problem.designed
        pos = list(vehicles[0].dynamics.position_indices)
        forcing = self.known_full.copy()
        for v in self.actuator_vehicles:
            if v.designed:
                x = states[self.designed_index_of(v.name)][:, pos]
                forcing += self.modal.source_projection(v.actuator, x)
        return forcing

    def designed_index_of(self, name: str) -> int:
        return [v.name for v in self.problem.designed].index(name)

    def field_guess(self, states, refine: int = 8) -> dict:
        """Forcing, modal states and sensor readings g (N, K, m) at the collocation times along guessed paths."""
        problem = self.problem
        vehicles = problem.designed
        pos = list(vehicles[0].dynamics.position_indices)
        forcing = self.forcing_along(states)
        if self.formulation == "balanced":
            w = self.response.simulate(self.times, forcing)
            return {"forcing": forcing, "w": w, "g": self.response.readings(w)}
        # states: Crank-Nicolson on a grid `refine` times finer than the collocation spacing
        paths = {v.name: Path(self.times, states[j][:, pos]) for j, v in enumerate(vehicles)}
        actuators = [v.input(paths.get(v.name)) for v in self.actuator_vehicles]
        steps = max(self.options.nfe * self.options.ncp * refine, 2)
        times, y_hat, g_hat = self.modal.simulate(actuators, float(self.times[-1]), steps)
        y = np.array([np.interp(self.times, times, y_hat[:, r]) for r in range(y_hat.shape[1])]).T
        g_hat = np.moveaxis(np.array([[np.interp(self.times, times, g_hat[:, i, r]) for r in range(g_hat.shape[2])]
                                      for i in range(g_hat.shape[1])]), 2, 0)  # (K, m, r)
        readings = []
        for v in self.sensor_vehicles:
            psi = (self.modal.mode_values(states[self.designed_index_of(v.name)][:, pos]) if v.designed
                   else self.given_modes[v.name])
            readings.append(np.einsum("kr,kir->ki", psi, g_hat))
        return {"forcing": forcing, "y_hat": y, "g_hat": g_hat, "g": np.array(readings)}

    def apply_guess(self, model, states, controls, guess: dict, r_scaled: np.ndarray) -> None:
        """The shared variables' start (`apply_trajectory_guess`), then the modal or balanced states."""
        apply_trajectory_guess(model, self.tau, states, controls, guess["g"], r_scaled)
        for k, t in enumerate(self.tau):
            if t == 0.0:
                continue
            if self.formulation == "balanced":
                for q in model.B:
                    model.W[q, t].set_value(float(guess["w"][k, q] / self.c_w[q]))
            else:
                for r in model.M:
                    model.Y[r, t].set_value(float(guess["y_hat"][k, r] / self.c_y))
                    for i in model.P:
                        model.G[i, r, t].set_value(float(guess["g_hat"][k, i, r] / self.c_g[i]))
