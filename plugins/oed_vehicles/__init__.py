"""Vehicle dynamics as an `oed` plugin: single and double integrators, differential drive."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oed import hookimpl
from oed.core.vehicles import Bounds, VehicleDynamics
from oed.errors import InputError


def _positive(field: str, value: float) -> float:
    value = float(value)
    if not (np.isfinite(value) and value > 0):
        raise InputError(field, f"must be a number > 0, got {value}")
    return value


@dataclass(frozen=True)
class SpeedOptions:
    """The options of `SingleIntegrator` (checked > 0 by it)."""

    max_speed: float = 0.7


@dataclass(frozen=True)
class DoubleIntegratorOptions:
    """The options of `DoubleIntegrator` (checked > 0 by it)."""

    max_acceleration: float = 5.0
    max_speed: float = 0.7


@dataclass(frozen=True)
class DifferentialDriveOptions:
    """The options of `DifferentialDrive` (speeds checked > 0 by it)."""

    max_speed: float = 0.7
    max_turn_rate: float = 10.0
    reverse: bool = True


class SingleIntegrator(VehicleDynamics):
    """dx/dt = u, each |u_k| <= max_speed (eqs. 50-51; the paper's 0.7)."""

    name = "single_integrator"
    Options = SpeedOptions  # a case file's options: the constructor's keywords, declared there once
    state_names = ("x1", "x2")
    control_names = ("u1", "u2")
    position_indices = (0, 1)

    def __init__(self, **options):
        opts = SpeedOptions(**options)
        self.max_speed = _positive("design.vehicle.max_speed", opts.max_speed)

    @property
    def control_bounds(self):
        return Bounds((-self.max_speed,) * 2, (self.max_speed,) * 2)

    @property
    def speed_bound(self):
        return float(np.sqrt(2.0) * self.max_speed)  # each component bounded: the diagonal is the fastest

    def rhs(self, state, control, math=np):
        return [control[0], control[1]]


class DoubleIntegrator(VehicleDynamics):
    """d2x/dt2 = u with |u_k| <= max_acceleration and |v_k| <= max_speed; starts at rest."""

    name = "double_integrator"
    Options = DoubleIntegratorOptions  # a case file's options: the constructor's keywords, declared there once
    state_names = ("x1", "x2", "v1", "v2")
    control_names = ("a1", "a2")
    position_indices = (0, 1)
    initial_conditions = {2: 0.0, 3: 0.0}  # at rest

    def __init__(self, **options):
        opts = DoubleIntegratorOptions(**options)
        self.max_acceleration = _positive("design.vehicle.max_acceleration", opts.max_acceleration)
        self.max_speed = _positive("design.vehicle.max_speed", opts.max_speed)

    @property
    def control_bounds(self):
        return Bounds((-self.max_acceleration,) * 2, (self.max_acceleration,) * 2)

    @property
    def state_bounds(self):
        inf, v = np.inf, self.max_speed
        return Bounds((-inf, -inf, -v, -v), (inf, inf, v, v))

    @property
    def speed_bound(self):
        return float(np.sqrt(2.0) * self.max_speed)  # each velocity component bounded by max_speed

    def rhs(self, state, control, math=np):
        return [state[2], state[3], control[0], control[1]]


class DifferentialDrive(VehicleDynamics):
    """Unicycle: x1' = v cos(phi), x2' = v sin(phi), phi' = omega (MAS-net robots)."""

    name = "differential_drive"
    Options = DifferentialDriveOptions  # a case file's options: the constructor's keywords, declared there once
    state_names = ("x1", "x2", "phi")
    control_names = ("v", "omega")
    position_indices = (0, 1)

    def __init__(self, **options):
        opts = DifferentialDriveOptions(**options)
        self.max_speed = _positive("design.vehicle.max_speed", opts.max_speed)
        self.max_turn_rate = _positive("design.vehicle.max_turn_rate", opts.max_turn_rate)
        self.reverse = bool(opts.reverse)

    @property
    def control_bounds(self):
        low = -self.max_speed if self.reverse else 0.0
        return Bounds((low, -self.max_turn_rate), (self.max_speed, self.max_turn_rate))

    @property
    def speed_bound(self):
        return float(self.max_speed)

    def first_guess_control(self):
        # at v = 0 the heading does not enter the dynamics and Ipopt stalls; drive ahead at half speed
        return np.array([self.max_speed / 2, 0.0])

    def rhs(self, state, control, math=np):
        return [control[0] * math.cos(state[2]), control[0] * math.sin(state[2]), control[1]]


VEHICLES = {v.name: v for v in (SingleIntegrator, DoubleIntegrator, DifferentialDrive)}


@hookimpl
def oed_vehicles():
    return dict(VEHICLES)
