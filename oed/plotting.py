"""Figures in the paper's style: the field, sensor paths in red, actuator paths in blue.

Static vehicles are an x; a moving vehicle's start is marked o and its end v
(Figs. 2 and 4-8). Figures are written atomically (`oed.storage`).
"""

from __future__ import annotations

import textwrap
from typing import Sequence

import numpy as np

from oed.geometry import Path

FORMATS = ("png", "pdf", "svg")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _drawable(text: str) -> str:
    """Text from a case file without control characters (no font has them; escapes show as \\x1b...)."""
    return "".join(c if c.isprintable() or c in "\n\t" else repr(c)[1:-1] for c in text)


def draw_paths(ax, paths: Sequence[Path], color: str, label: str, times: np.ndarray) -> None:
    for j, path in enumerate(paths):
        tag = label if j == 0 else None
        if path.is_static:
            ax.plot(*path.points[0], "x", color=color, ms=10, mew=2.5, label=tag)
            continue
        xy = path.position(times)
        ax.plot(xy[:, 0], xy[:, 1], "-", color=color, lw=2, label=tag)
        ax.plot(*xy[0], "o", color=color, ms=8, mfc="none", mew=2)
        ax.plot(*xy[-1], "v", color=color, ms=8)


def plot_field_and_paths(solution, sensor_paths: Sequence[Path], actuator_paths: Sequence[Path] = (),
                         time: float | None = None, title: str = "", out=None, window=None):
    """Contours of the state y at `time` (default: the final time) with the fleet's paths over `window`."""
    plt = _pyplot()
    t = solution.times[-1] if time is None else time
    grid = np.linspace(0, 1, 101)
    x1, x2 = np.meshgrid(grid, grid, indexing="ij")
    y = solution.evaluate(np.column_stack([x1.ravel(), x2.ravel()]), np.full(x1.size, t)).y.reshape(x1.shape)
    fig, ax = plt.subplots(figsize=(5.6, 5))
    contour = ax.contourf(x1, x2, y, levels=20, cmap="viridis")
    fig.colorbar(contour, ax=ax, label=f"state y(x, t={t:.3g})")
    t0, tf = (solution.times[0], solution.times[-1]) if window is None else (window.t0, window.tf)
    times = np.linspace(t0, tf, 201)
    draw_paths(ax, sensor_paths, "red", "sensors", times)
    draw_paths(ax, actuator_paths, "blue", "actuators", times)
    ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="$x_1$", ylabel="$x_2$", aspect="equal")
    ax.set_title(textwrap.fill(_drawable(title), 48), fontsize=9)
    if len(sensor_paths) or len(actuator_paths):
        ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    if out is not None:
        from oed import storage

        storage.write_figure(out, fig)
        plt.close(fig)
    return fig


def plot_design(problem, result, title: str = "", out=None):
    """The optimized trajectories over the field they produce, with the vehicles that were given."""
    plan = result.plan
    sensors, actuators = problem.fleet_along(plan.trajectories)
    solution = problem.solve(plan.theta, actuators)
    value = plan.criteria_hifi.get(plan.criterion)
    label = title
    if value is not None:
        label = f"{title}\nPsi_{plan.criterion} = {value:.5g} (high fidelity), {plan.status}"
    return plot_field_and_paths(solution, [s.path for s in sensors], [a.path for a in actuators], title=label,
                                out=out, window=plan.window)
