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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
