"""Small pictures like the paper's Figs. 4-8 from saved designs: one row of panels per sensor setup.

    python benchmarks/actuator_images.py results/table1_pyomo_modal docs/images      # table1_case{1..5}.png
    python benchmarks/actuator_images.py --joint results/joint docs/images            # joint_<case>.png

Each panel: the state y at t = 1 driven by the designed actuators, static sensors
as a red x, sensor paths red, actuator paths blue, o at the start and v at the
end (as `oed run` draws them, `oed.plotting.draw_paths`), Psi_D at high fidelity
in the title. Written as palette PNGs (32 colours) so that each is a few tens of KB.
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def panel(ax, problem, result, title: str) -> None:
    from oed.plotting import draw_paths

    plan = result.plan
    sensors, actuators = problem.fleet_along(plan.trajectories)
    solution = problem.solve(plan.theta, actuators)
    grid = np.linspace(0, 1, 61)
    x1, x2 = np.meshgrid(grid, grid, indexing="ij")
    y = solution.evaluate(np.column_stack([x1.ravel(), x2.ravel()]), np.full(x1.size, solution.times[-1])).y
    ax.contourf(x1, x2, y.reshape(x1.shape), levels=12, cmap="viridis")
    times = np.linspace(plan.window.t0, plan.window.tf, 201)
    draw_paths(ax, [s.path for s in sensors], "red", "sensors", times)
    draw_paths(ax, [a.path for a in actuators], "blue", "actuators", times)
    ax.set(xlim=(0, 1), ylim=(0, 1), aspect="equal", xticks=[0, 0.5, 1], yticks=[0, 0.5, 1])
    ax.tick_params(labelsize=6)
    ax.set_title(f"{title}\nPsi_D = {plan.value_hifi:.3f}", fontsize=7)


def save_small(fig, path: Path) -> None:
    from PIL import Image

    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=110, format="png")
    image = Image.open(io.BytesIO(buffer.getvalue())).convert("RGB").quantize(colors=32)
    path.parent.mkdir(parents=True, exist_ok=True)
    image.save(path, optimize=True)


def table1(results: Path, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import oed
    from oed.design.multistart import load_result

    for setup in range(1, 6):
        fig, axes = plt.subplots(1, 3, figsize=(6.6, 2.5))
        for k, ax in enumerate(axes):
            cell = f"case{setup}_{k + 1}act"
            case = oed.load_case(ROOT / "cases" / "table1" / f"{cell}.toml")
            panel(ax, oed.design_problem(case), load_result(results / cell), f"case {setup}, {k + 1} actuator(s)")
        fig.tight_layout()
        save_small(fig, out / f"table1_case{setup}.png")
        plt.close(fig)


def joint(results: Path, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import oed
    from oed.design.multistart import load_result

    names = sorted(p.name for p in results.iterdir() if (p / "design.json").exists())
    fig, axes = plt.subplots(1, len(names), figsize=(2.2 * len(names), 2.5))
    for ax, name in zip(np.atleast_1d(axes), names):
        case = oed.load_case(ROOT / "cases" / "joint" / f"{name}.toml")
        panel(ax, oed.design_problem(case), load_result(results / name), name.replace("_", " "))
    fig.tight_layout()
    save_small(fig, out / "joint.png")
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results")
    parser.add_argument("out")
    parser.add_argument("--joint", action="store_true")
    args = parser.parse_args(argv)
    (joint if args.joint else table1)(Path(args.results), Path(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
