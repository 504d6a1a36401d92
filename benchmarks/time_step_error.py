"""The FIM's time-discretization error against the time step: why diffusion2d refuses dt = tf / nt > 0.25.

    python benchmarks/time_step_error.py

Fig. 2a's theta^0 (0.1, 0.6, 0.8), three static sensors, a 12 x 12 grid; the reference is nt = 2560 per unit
of time on the same grid, so only the time error (Crank-Nicolson, second order in dt) is measured. Prints the
largest relative error of a FIM entry for each time step, over horizons of 1 and 10.
"""

from __future__ import annotations

import numpy as np

from oed.core.fim import fisher_information
from oed.core.fleet import Sensor
from oed.core.geometry import Path, Window
from oed_diffusion.model import Diffusion2D

SENSORS = [Sensor(Path.static(p), 1.0) for p in ([0.3, 0.4], [0.7, 0.6], [0.5, 0.2])]
THETA = np.array([0.1, 0.6, 0.8])


def fim(nt: int, tf: float) -> np.ndarray:
    """Eq. 8 of the three sensors; the model is built directly, since case files refuse dt > 0.25."""
    solution = Diffusion2D(nx=12, nt=nt).solve(THETA, tf)
    return fisher_information(solution, SENSORS, Window(0.0, tf))


def main() -> None:
    for tf in (1.0, 10.0):
        reference = fim(int(2560 * tf), tf)
        for dt in (1.0, 0.5, 0.25, 0.125, 0.0625, 0.025):
            nt = int(round(tf / dt))
            if nt < 2:
                continue
            error = np.max(np.abs(fim(nt, tf) - reference)) / np.max(np.abs(reference))
            print(f"horizon {tf:g}: dt = {tf / nt:<7g} largest relative error of a FIM entry {error:.3g}")


if __name__ == "__main__":
    main()
