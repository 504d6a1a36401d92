"""The sensors of a fleet; actuators are the model's typed inputs (`oed.core.model.Actuator`).

Both follow a `Path` (`oed.core.geometry`).
"""

from __future__ import annotations

from dataclasses import dataclass

from oed.core.validate import sigma as check_sigma
from oed.core.geometry import Path
from oed.core.model import Actuator

__all__ = ["Actuator", "Path", "Sensor"]


@dataclass(frozen=True)
class Sensor:
    """A pointwise sensor z = y(x(t), t) + noise of standard deviation sigma (eqs. 4-5)."""

    path: Path
    sigma: float = 1.0
    name: str = ""

    def __post_init__(self):
        check_sigma(self.sigma, f"{self.name or 'sensor'}.sigma")

    def moved(self, path: Path) -> "Sensor":
        return Sensor(path, self.sigma, self.name)
