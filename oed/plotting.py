"""Figures in the paper's style: the field, sensor paths in red, actuator paths in blue.

Static sensors are a red x; a moving vehicle's start is marked o and its end v.
"""

from __future__ import annotations

import textwrap
from typing import Sequence

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_paths(ax, paths: Sequence, color: str, label: str, times: np.ndarray) -> None:
    for j, path in enumerate(paths):
        tag = label if j == 0 else None
        if path.is_static:
            ax.plot(*path.points[0], "x", color=color, ms=10, mew=2.5, label=tag)
            continue
        xy = path.position(times)
        ax.plot(xy[:, 0], xy[:, 1], "-", color=color, lw=2, label=tag)
        ax.plot(*xy[0], "o", color=color, ms=8, mfc="none", mew=2)
        ax.plot(*xy[-1], "v", color=color, ms=8)


def plot_field_and_paths(solution, sensors, actuators=(), time: float | None = None, title: str = "", out=None):
    """Contours of the state y at `time` (default: the final time) with the fleet's paths."""
    plt = _pyplot()
    t = solution.times[-1] if time is None else time
    grid = np.linspace(0, 1, 101)
    x1, x2 = np.meshgrid(grid, grid, indexing="ij")
    y = solution.evaluate(np.column_stack([x1.ravel(), x2.ravel()]), np.full(x1.size, t)).y.reshape(x1.shape)
    fig, ax = plt.subplots(figsize=(5.6, 5))
    contour = ax.contourf(x1, x2, y, levels=20, cmap="viridis")
    fig.colorbar(contour, ax=ax, label=f"state y(x, t={t:.3g})")
    times = np.linspace(0, solution.times[-1], 201)
    draw_paths(ax, [s.path for s in sensors], "red", "sensors", times)
    draw_paths(ax, [a.path for a in actuators], "blue", "actuators", times)
    ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="$x_1$", ylabel="$x_2$", aspect="equal")
    ax.set_title(textwrap.fill(title, 48), fontsize=9)
    if sensors or actuators:
        ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    if out is not None:
        fig.savefig(out, dpi=120)
        plt.close(fig)
    return fig


def plot_design(solution, design, actuators=(), title: str = "", out=None, fixed_sensors=()):
    """The optimized trajectories over the field, as `plot_field_and_paths` draws them."""
    sensors = [*fixed_sensors]
    from oed.fleet import Path, Sensor

    for j, name in enumerate(design.names):
        sensors.append(Sensor(Path(design.times, design.positions[j]) if design.positions.shape[1] > 1
                              else Path.static(design.positions[j, 0]), name=name))
    value = design.criteria_hifi.get(design.criterion)
    label = f"{title}\nPsi_{design.criterion} = {value:.5g} (high fidelity), {design.status}" if value is not None else title
    return plot_field_and_paths(solution, sensors, actuators, title=label, out=out)
