"""The error of the online cases' truth and model against converged references, and what it does to chi^2.

    python benchmarks/truth_online.py

Samples y at theta_true = (0.15, 0.5, 0.7) where the online cases sample (every 0.01 on [0, 1]) at seven
points (the three fixed starts of section 6.3 and four more, two of them near the boundary x1 = 0 where the
wave's forcing is switched on at t = 0), from solves of the diffusion model on several discretizations:

- two references, both Richardson-extrapolated on 119 x 119 nodes and 1600 steps: one plain Crank-Nicolson,
  one started with 8 Rannacher steps (their difference measures what neither resolves);
- the cases' truth (89 x 89, 1200 steps, extrapolated) and the former one (89 x 89, 200 steps);
- the cases' model (61 x 61, 400 steps, one Rannacher step, extrapolated) and the former one (61 x 61, 200).

It prints the largest |y - reference| over the seven points at t = 0.01, 0.02, 0.03-0.05, 0.06-0.2 and
0.21-1, against each reference, with each solve's time. At sigma = 1e-4 an error of 1e-5 is 0.1 sigma.

Then what tests/test_online_truth.py tests: noise-free samples of the truth (three sensors on fixed paths from
the starts, every 0.01, 300 samples, sigma = 1e-4) fitted by each model; the misfit min ||r||^2 is the
noncentrality lambda of ||r||^2 of a noisy fit (chi^2 with 297 degrees of freedom shifted by lambda), printed
with the probability that ||r||^2 falls outside chi^2(297)'s central 99.9% interval.
"""

from __future__ import annotations

import time

import numpy as np

THETA_TRUE = (0.15, 0.5, 0.7)
POINTS = np.array([[0.1, 0.1], [0.1, 0.5], [0.1, 0.9], [0.3, 0.5], [0.5, 0.2], [0.05, 0.5], [0.2, 0.3]])
SOLVES = {
    "reference A (R 119x1600, 8 Rannacher steps)": dict(nx=119, nt=1600, richardson=True, startup_steps=8,
                                                        store_every=8),
    "reference B (R 119x1600)": dict(nx=119, nt=1600, richardson=True, store_every=8),
    "truth (R 89x1200)": dict(nx=89, nt=1200, richardson=True, store_every=6),
    "former truth (R 89x200)": dict(nx=89, nt=200, richardson=True),
    "model (R 61x400, 1 Rannacher step)": dict(nx=61, nt=400, richardson=True, startup_steps=1, store_every=2),
    "former model (R 61x200)": dict(nx=61, nt=200, richardson=True),
}
BANDS = (("t = 0.01", slice(0, 1)), ("0.02", slice(1, 2)), ("0.03-0.05", slice(2, 5)), ("0.06-0.2", slice(5, 20)),
         ("0.21-1", slice(20, 100)))


def main() -> int:
    from oed_diffusion.model import Diffusion2D

    times = np.round(np.arange(1, 101) * 0.01, 12)
    x = np.repeat(POINTS[None], times.size, 0).reshape(-1, 2)
    t = np.repeat(times, len(POINTS))
    values = {}
    for name, options in SOLVES.items():
        clock = time.perf_counter()
        values[name] = Diffusion2D(**options).solve(THETA_TRUE).evaluate(x, t).y.reshape(times.size, -1)
        print(f"{name}: {time.perf_counter() - clock:.1f} s", flush=True)
    names = list(SOLVES)
    for reference in names[:2]:
        print(f"\nlargest |y - y_ref| over the 7 points, {reference}:")
        print(f"{'':>44}" + "".join(f"{band:>11}" for band, _ in BANDS))
        for name in names:
            if name == reference:
                continue
            error = np.abs(values[name] - values[reference])
            print(f"{name:>44}" + "".join(f"{error[rows].max():11.1e}" for _, rows in BANDS))
    chi2_consistency()
    return 0


def chi2_consistency() -> None:
    from scipy import stats

    from oed.core.fleet import Path, Sensor
    from oed_diffusion.model import Diffusion2D
    from oed_online import LeastSquaresEstimator, PDESimulator

    sensors = [Sensor(Path.waypoints([[0.1, y], [0.7, y + 0.05]], 0.0, 1.0), 1e-4, f"s{j + 1}")
               for j, y in enumerate((0.1, 0.5, 0.85))]
    data = PDESimulator(Diffusion2D, THETA_TRUE, sample_every=0.01, grid=SOLVES["truth (R 89x1200)"],
                        noise=False).setup().make_step(0.0, 1.0, sensors)
    dof = len(data) - 3
    low, high = stats.chi2.ppf([0.0005, 0.9995], dof)
    print(f"\nnoise-free fit to {len(data)} samples of the truth at sigma = 1e-4; chi^2({dof}) 99.9%: "
          f"[{low:.1f}, {high:.1f}]")
    for name in ("model (R 61x400, 1 Rannacher step)", "former model (R 61x200)"):
        fit = LeastSquaresEstimator(Diffusion2D(**SOLVES[name]), (0.1, 0.6, 0.8)).setup().make_step(data)
        lam = fit.residual_norm ** 2
        outside = stats.ncx2.sf(high, dof, lam) + stats.ncx2.cdf(low, dof, lam)
        print(f"{name:>44}: lambda = {lam:.2f}, mean reduced chi^2 {(dof + lam) / dof:.3f}, "
              f"P(outside the interval) = {outside:.3g} ({fit.status})")


if __name__ == "__main__":
    raise SystemExit(main())
