"""The model's bias in the online estimate: theta fitted to noise-free samples of finer (truth) solutions.

    python benchmarks/bias_online.py [RUN_FOLDER]   (default results/fig10, from `oed online cases/fig10.toml`)

Takes the sample times and positions of an online run (its online.npz: 3 sensors, 300 samples), evaluates
noise-free data from several "truth" solutions at theta_true = (0.15, 0.5, 0.7) and fits theta to each with
the least-squares estimator (tolerances 1e-10) on several design models, from theta^0. The difference
theta_hat - theta_true is the bias the model's discretization error causes; it is printed beside the
standard errors of sigma = 1e-4 (Fig. 9; they scale with sigma). Models: the plain 60 x 60 x 120 grid
(the default), Richardson-extrapolated grids (`richardson = true`; with 100 steps the coarse grid's steps,
0.02 apart, miss every other sample time; "R 61x400 s1", the cases' model: 400 steps, one Rannacher step), and
the truths: plain 90 x 90 x 180 (the simulator's default), extrapolated 89 x 89 x 200 (the cases' former truth),
179 x 179 x 360 and 89 x 89 x 1200 (the cases' truth).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

THETA_TRUE = np.array([0.15, 0.5, 0.7])
THETA0 = (0.1, 0.6, 0.8)
SIGMA = 1e-4


def main() -> int:
    from oed.closedloop.measurements import Measurements
    from oed_diffusion.model import Diffusion2D
    from oed_online import LeastSquaresEstimator

    folder = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("results") / "fig10"
    run = np.load(folder / "online.npz")
    times, sensor, positions = run["data_times"], run["data_sensor"], run["data_positions"]
    truths = {"plain 90x180": Diffusion2D(nx=90, nt=180),
              "R 89x200": Diffusion2D(nx=89, nt=200, richardson=True),
              "R 179x360": Diffusion2D(nx=179, nt=360, richardson=True),
              "R 89x1200": Diffusion2D(nx=89, nt=1200, richardson=True, store_every=6)}  # the cases' truth
    models = {"plain 60x120": Diffusion2D(nx=60, nt=120),
              "R 61x122": Diffusion2D(nx=61, nt=122, richardson=True),
              "R 61x200": Diffusion2D(nx=61, nt=200, richardson=True),
              "R 61x100": Diffusion2D(nx=61, nt=100, richardson=True),  # the coarse steps miss half the samples
              "R 89x200": Diffusion2D(nx=89, nt=200, richardson=True),
              "R 61x400 s1": Diffusion2D(nx=61, nt=400, richardson=True, startup_steps=1, store_every=2)}  # cases'
    data = {}
    for name, truth in truths.items():
        clock = time.perf_counter()
        values = truth.solve(THETA_TRUE).evaluate(positions, times).y
        data[name] = Measurements(times, sensor, positions, values, np.full(times.size, SIGMA))
        print(f"truth {name}: one solve {time.perf_counter() - clock:.2f} s")
    print(f"{len(times)} samples of {folder}; bias = theta_hat - theta_true from noise-free data, and in standard "
          f"errors at sigma = {SIGMA:g}")
    print(f"{'model':>13} {'s/solve':>8} {'truth':>12} {'bias theta1':>12} {'theta2':>10} {'theta3':>10}   "
          f"{'bias / se':>22}")
    for name, model in models.items():
        clock = time.perf_counter()
        model.solve(THETA_TRUE)
        seconds = time.perf_counter() - clock
        for truth, samples in data.items():
            estimate = LeastSquaresEstimator(model, THETA0).setup().make_step(samples)
            bias = estimate.theta_hat - THETA_TRUE
            ratio = ", ".join(f"{v:+.2f}" for v in bias / estimate.standard_errors)
            print(f"{name:>13} {seconds:8.2f} {truth:>12} {bias[0]:+12.2e} {bias[1]:+10.2e} {bias[2]:+10.2e}   "
                  f"({ratio})" + ("" if estimate.success else f" {estimate.status}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
