"""Figures in the paper's style: the field, sensor paths in red, actuator paths in blue.

Static vehicles are an x; a moving vehicle's start is marked o and its end v
(Figs. 2 and 4-8). Figures are written atomically (`oed.io.storage`).

(Over 400 lines: every figure shares the one deferred matplotlib import and the helper process that draws
while a design runs (`FigureWriter`); the certificate's picture is `oed.certificate.picture`.)
"""

from __future__ import annotations

import io
import multiprocessing
import os
import signal
import sys
import textwrap
import threading
from dataclasses import dataclass
from pathlib import Path as Path_
from typing import Sequence

import numpy as np

from oed.core.geometry import Box, Path
from oed.io import storage

FORMATS = ("png", "pdf", "svg")


def _pyplot():
    import matplotlib  # deferred, as every matplotlib import here: about 0.4 s, and a run may draw nothing

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _figure(**kw):
    """A figure drawn by Agg without pyplot (importing pyplot and its backend machinery costs more than the
    drawing), for figures that are only written to a file."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kw)
    FigureCanvasAgg(fig)
    return fig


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


@dataclass(frozen=True)
class FieldPicture:
    """What a field-and-paths figure shows, computed without matplotlib (so it can be drawn elsewhere,
    `FigureWriter`): the state y on a grid at one time (NaN outside the domain), the paths and the times
    they are drawn at, the title, the domain."""

    x1: np.ndarray  # (101, 101)
    x2: np.ndarray
    y: np.ndarray
    time: float
    sensor_paths: tuple
    actuator_paths: tuple
    path_times: np.ndarray
    title: str
    domain: object


def field_picture(solution, sensor_paths: Sequence[Path], actuator_paths: Sequence[Path] = (),
                  time: float | None = None, title: str = "", window=None, domain=None) -> FieldPicture:
    """The state y at `time` (default: the final time) on a 101 x 101 grid over `domain` (default the unit
    square; NaN outside it), with the fleet's paths over `window`."""
    t = solution.times[-1] if time is None else time
    domain = Box((0.0, 0.0), (1.0, 1.0)) if domain is None else domain
    (lo1, lo2), (hi1, hi2) = domain.lower, domain.upper
    x1, x2 = np.meshgrid(np.linspace(lo1, hi1, 101), np.linspace(lo2, hi2, 101), indexing="ij")
    points = np.column_stack([x1.ravel(), x2.ravel()])
    inside = domain.contains(points)
    y = np.full(x1.size, np.nan)
    y[inside] = solution.evaluate(points[inside], np.full(int(inside.sum()), t)).y
    t0, tf = (solution.times[0], solution.times[-1]) if window is None else (window.t0, window.tf)
    return FieldPicture(x1, x2, y.reshape(x1.shape), float(t), tuple(sensor_paths), tuple(actuator_paths),
                        np.linspace(t0, tf, 201), title, domain)


def draw_field_picture(picture: FieldPicture, out=None):
    """Contours of the state with the paths over them (sensors red, actuators blue); written to `out` if given."""
    domain = picture.domain
    (lo1, lo2), (hi1, hi2) = domain.lower, domain.upper
    width = 5.6 * min(2.0, max(0.6, (hi1 - lo1) / (hi2 - lo2)))
    fig = _figure(figsize=(width, 5))
    ax = fig.add_subplot()
    contour = ax.contourf(picture.x1, picture.x2, np.ma.masked_invalid(picture.y), levels=20, cmap="viridis")
    if not isinstance(domain, Box):
        domain.draw(ax)
    fig.colorbar(contour, ax=ax, label=f"state y(x, t={picture.time:.3g})")
    draw_paths(ax, picture.sensor_paths, "red", "sensors", picture.path_times)
    draw_paths(ax, picture.actuator_paths, "blue", "actuators", picture.path_times)
    ax.set(xlim=(lo1, hi1), ylim=(lo2, hi2), xlabel="$x_1$", ylabel="$x_2$", aspect="equal")
    ax.set_title(textwrap.fill(_drawable(picture.title), 48), fontsize=9)
    if len(picture.sensor_paths) or len(picture.actuator_paths):
        ax.legend(loc="upper right", fontsize=8)
    # fixed margins: room for the axis labels, the colorbar's label and a title of up to three lines
    # (tight_layout measured every text for the same result, and cost about as much as the drawing)
    fig.subplots_adjust(left=0.62 / width, right=1 - 0.22 / width, bottom=0.1, top=0.86)
    if out is not None:
        storage.write_figure(out, fig)
    return fig


def plot_field_and_paths(solution, sensor_paths: Sequence[Path], actuator_paths: Sequence[Path] = (),
                         time: float | None = None, title: str = "", out=None, window=None, domain=None):
    """Contours of the state y at `time` (default: the final time) with the fleet's paths over `window`.

    `domain` (default the unit square): the field is drawn where it contains the plotting grid, and
    its boundary and holes over it.
    """
    return draw_field_picture(field_picture(solution, sensor_paths, actuator_paths, time, title, window, domain),
                              out)


def design_picture(problem, result, title: str = "") -> FieldPicture:
    """The optimized trajectories over the field they produce, with the vehicles that were given."""
    plan = result.plan
    sensors, actuators = problem.fleet_along(plan.trajectories)
    solution = problem.solve(plan.theta, actuators)
    value = plan.criteria_hifi.get(plan.criterion)
    label = title
    if value is not None:
        label = f"{title}\nPsi_{plan.criterion} = {value:.5g} (high fidelity), {plan.status}"
    return field_picture(solution, [s.path for s in sensors], [a.path for a in actuators], title=label,
                         window=plan.window, domain=problem.model.domain)


def plot_design(problem, result, title: str = "", out=None):
    """The optimized trajectories over the field they produce, with the vehicles that were given."""
    return draw_field_picture(design_picture(problem, result, title), out)


class FigureWriter:
    """Writes field pictures from a helper process started ahead of the work they show, so that importing
    matplotlib (about 0.4 s, more than drawing one) overlaps that work on another core: `oed run` starts one
    before its design and hands it the picture at the end. Where a process cannot be forked safely (not
    Linux, one core, or this process already runs other threads, which a fork would copy mid-work), or the
    helper stops, the picture is drawn here instead; the file is the same either way.

    The helper never outlives the run: it reads its pictures from a pipe and ends when the pipe closes (the
    run closed it, or died: even by kill -9) or its parent is gone (checked every `HELPER_POLL` s); it ignores
    Ctrl-C (the run's) and dies of SIGTERM and SIGHUP. `close` ends it at once, whatever it was doing."""

    def __init__(self):
        self._process = self._pipe = None
        if sys.platform.startswith("linux") and (os.cpu_count() or 1) > 1 and threading.active_count() == 1:
            context = multiprocessing.get_context("fork")
            try:
                mine, theirs = context.Pipe()
                self._process = context.Process(target=_figure_helper, args=(theirs, mine, os.getpid()),
                                                name="oed-figures", daemon=True)
                self._process.start()  # its first act is matplotlib's import
                theirs.close()
                self._pipe = mine
            except OSError:
                self._process = self._pipe = None

    @property
    def in_helper(self) -> bool:
        return self._pipe is not None

    @property
    def helper_pid(self) -> int | None:
        return self._process.pid if self._process is not None else None

    def write(self, picture: FieldPicture, out) -> None:
        """`out` drawn (its format from the suffix) and written here, atomically (`oed.io.storage`): the helper only
        renders the bytes."""
        suffix = Path_(out).suffix
        if self._pipe is not None:
            try:
                self._pipe.send((picture, suffix))
                drawn, data = self._pipe.recv()
            except (EOFError, OSError):  # the helper died (killed, out of memory): draw here
                self.close()
            except BaseException:  # interrupted while it draws: its answer would come too late for anyone
                self.close()
                raise
            else:
                if drawn:
                    storage.write_bytes(out, data)
                    return  # otherwise it failed: drawn here, the same error is raised here
        storage.write_bytes(out, field_picture_bytes(picture, suffix))

    def close(self) -> None:
        """The helper ended now: its pipe closed (it exits when it sees that), then it is stopped if it has not."""
        pipe, process, self._pipe, self._process = self._pipe, self._process, None, None
        if pipe is not None:
            pipe.close()
        if process is not None:
            process.join(HELPER_EXIT)
            if process.is_alive():  # still importing matplotlib or drawing: nothing of it is wanted any more
                process.kill()
                process.join()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


HELPER_POLL = 1.0  # seconds between the helper's checks that its parent is alive
HELPER_EXIT = 0.5  # seconds a closed helper gets to exit by itself


def _figure_helper(pipe, parents_end, parent: int) -> None:
    """The helper process: matplotlib imported, then pictures from `pipe` drawn until it closes or the parent
    is gone. Ctrl-C is for the run (which ends this); SIGTERM and SIGHUP end it as they would any process."""
    parents_end.close()  # else its own copy would keep the pipe open after the parent died
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for signum in (signal.SIGTERM, signal.SIGHUP):  # not the run's handlers, inherited through the fork
        signal.signal(signum, signal.SIG_DFL)
    _warm_up()
    while True:
        try:
            if not pipe.poll(HELPER_POLL):
                if os.getppid() != parent:
                    os._exit(0)
                continue
            picture, suffix = pipe.recv()
        except (EOFError, OSError):  # the run closed the pipe, or died
            os._exit(0)
        try:
            answer = (True, field_picture_bytes(picture, suffix))
        except Exception as exc:  # noqa: BLE001 (the run draws it itself, and meets the error there)
            answer = (False, f"{type(exc).__name__}: {exc}")
        try:
            pipe.send(answer)
        except OSError:
            os._exit(0)


def _warm_up() -> None:
    """A small figure drawn once: matplotlib, the fonts and the contour code loaded before the first picture."""
    fig = _figure(figsize=(1, 1))
    ax = fig.add_subplot()
    fig.colorbar(ax.contourf(np.arange(4.0).reshape(2, 2), levels=3), ax=ax, label="y")
    ax.set_title("y")
    fig.savefig(io.BytesIO(), format="png", dpi=20)


def field_picture_bytes(picture: FieldPicture, suffix: str) -> bytes:
    """The picture drawn and encoded (png, pdf or svg, by `suffix`), what the helper process sends back."""
    return storage.figure_bytes(draw_field_picture(picture), suffix)


def plot_online(summary: dict, arrays: dict, out=None, title: str = ""):
    """The three panels of Figs. 9-11 from an online run's summary and arrays (`oed.closedloop.online_run`):

    (a) the sensors' executed trajectories, one colour per segment (o start, v end);
    (b) theta_hat over time with +-2 standard-deviation bands, theta_true dashed;
    (c) the measurements (dots) against the model at the final theta_hat along the paths (lines).
    """
    plt = _pyplot()
    fig, (ax_a, ax_b, ax_c) = plt.subplots(1, 3, figsize=(16, 4.9))
    _online_paths(ax_a, summary, arrays)
    _online_estimates(ax_b, summary, arrays)
    _online_measurements(ax_c, arrays)
    if title:
        fig.suptitle(textwrap.fill(title, 120), fontsize=10)
    fig.tight_layout()
    if out is not None:
        storage.write_figure(out, fig)
        plt.close(fig)
    return fig


def _online_paths(ax, summary: dict, arrays: dict) -> None:
    """Panel (a): the executed trajectories, one colour per segment, the first plan dashed."""
    from matplotlib import colormaps  # deferred with pyplot: matplotlib loads only when a figure is drawn

    segments = np.asarray(arrays["path_segment"], dtype=int)
    count = max(len(summary.get("replan_times", [])) + 1, int(segments.max()) + 1 if segments.size else 1)
    colours = colormaps["viridis"](np.linspace(0.0, 0.92, count))
    positions = np.asarray(arrays["path_positions"])
    if "first_plan_positions" in arrays:  # what the vehicles would have done without re-planning
        first = np.asarray(arrays["first_plan_positions"])
        for j in range(first.shape[0]):
            ax.plot(first[j, :, 0], first[j, :, 1], "--", color="0.55", lw=1,
                    label=r"first plan ($\theta^0$)" if j == 0 else None)
    for j in range(positions.shape[0]):
        for k in np.unique(segments):
            xy = positions[j, segments == k]
            ax.plot(xy[:, 0], xy[:, 1], "-", color=colours[k], lw=2.2)
        if positions.shape[1]:
            ax.plot(*positions[j, 0], "o", color="k", ms=7, mfc="none", mew=1.5)
            ax.plot(*positions[j, -1], "v", color="k", ms=7)
            ax.annotate(str(arrays["names"][j]), positions[j, 0], textcoords="offset points", xytext=(-14, 4),
                        fontsize=8)
    bounds = [0.0, *summary.get("replan_times", []), 1.0]
    for k in range(min(count, len(bounds) - 1)):
        ax.plot([], [], "-", color=colours[k], lw=2.2, label=f"[{bounds[k]:g}, {bounds[k + 1]:g}]")
    ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="$x_1$", ylabel="$x_2$", aspect="equal",
           title="(a) sensor trajectories, colour = segment")
    ax.legend(fontsize=6, loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False)


def _online_estimates(ax, summary: dict, arrays: dict) -> None:
    """Panel (b): theta_hat over time with +-2 standard-deviation bands, theta_true dashed."""
    times = np.asarray(arrays["estimate_times"])
    theta = np.asarray(arrays["estimate_theta"])
    cov = np.asarray(arrays["estimate_covariance"])
    truth = np.asarray(summary["theta_true"])
    for i in range(theta.shape[1]):
        colour = f"C{i}"
        ax.plot(times, theta[:, i], "o-", color=colour, ms=3.5, label=fr"$\hat\theta_{i + 1}$")
        sd = np.sqrt(np.clip(cov[:, i, i], 0.0, None))
        ok = np.isfinite(sd)
        ax.fill_between(times[ok], theta[ok, i] - 2 * sd[ok], theta[ok, i] + 2 * sd[ok], color=colour, alpha=0.25,
                        lw=0)
        ax.axhline(truth[i], color=colour, ls="--", lw=1, label=fr"$\theta_{i + 1}$ true")
    values = np.concatenate([theta.ravel(), truth])
    margin = 0.15 * (values.max() - values.min()) + 0.02  # a band wider than that (the first estimates) is cut
    ax.set(xlabel="t", ylabel=r"$\hat\theta$", xlim=(0, 1), ylim=(values.min() - margin, values.max() + margin),
           title=r"(b) estimates, $\pm 2$ standard deviations")
    ax.legend(fontsize=7, ncol=2)


def _online_measurements(ax, arrays: dict) -> None:
    """Panel (c): the measurements (dots) against the model at the final theta_hat along the paths (lines)."""
    t = np.asarray(arrays["data_times"])
    sensor = np.asarray(arrays["data_sensor"])
    z = np.asarray(arrays["data_values"])
    model = np.asarray(arrays["model_values"])
    for j in np.unique(sensor):
        mine = sensor == j
        label = str(arrays["names"][j]) if j < len(arrays["names"]) else f"sensor {j}"
        ax.plot(t[mine], z[mine], ".", color=f"C{j}", ms=3, label=f"{label}: z")
        ax.plot(t[mine], model[mine], "-", color=f"C{j}", lw=1, label=fr"{label}: y($\hat\theta$)")
    ax.set(xlabel="t", ylabel="measurement", xlim=(0, 1), title=r"(c) measurements and the model at $\hat\theta$")
    if t.size:
        ax.legend(fontsize=7, ncol=2)


def plot_landscape(result, count: int, title: str = "", out=None):
    """The `count` best distinct optima of a result's global phase side by side (`DesignResult.landscape`):
    the designed vehicles' paths (sensors red, actuators blue) with the given ones, each panel titled with its
    Psi on the cheap model and how many starts ended there."""
    plt = _pyplot()
    landscape = result.landscape
    optima = landscape.optima[:count]
    plan = result.plan
    fig, axes = plt.subplots(1, len(optima), figsize=(3.6 * len(optima), 3.9), squeeze=False)
    times = np.linspace(plan.window.t0, plan.window.tf, 201)
    given = {role: [Path(np.array(p["times"]), np.array(p["points"])) for p in result.given.get(f"{role}s", {}).values()]
             for role in ("sensor", "actuator")}
    colours = {"sensor": "red", "actuator": "blue"}
    for rank, (ax, optimum) in enumerate(zip(axes[0], optima)):
        for role in ("sensor", "actuator"):
            mine = [Path(optimum.times, k) for k, r in zip(optimum.knots, plan.roles) if r == role]
            draw_paths(ax, given[role] + mine, colours[role], f"{role}s", times)
        ax.set(xlim=(0, 1), ylim=(0, 1), aspect="equal", xticks=[0, 0.5, 1], yticks=[0, 0.5, 1])
        ax.set_title(f"#{rank + 1}: Psi_{landscape.criterion} {optimum.psi:.4f}\n{optimum.count} of "
                     f"{landscape.starts} starts", fontsize=9)
    if title:
        fig.suptitle(textwrap.fill(_drawable(title), 120), fontsize=10)
    fig.tight_layout()
    if out is not None:
        storage.write_figure(out, fig)
        plt.close(fig)
    return fig


def plot_robust(result, title: str = "", out=None):
    """A robust design ([design.robust], `DesignResult.robust`) beside the nominal one: their paths (robust
    solid, nominal dashed; sensors red, actuators blue) and, on the right, each design's per-sample scores on
    the planning samples, sorted (the distribution the aggregate is taken over)."""
    plt = _pyplot()
    robust, plan = result.robust, result.plan
    fig, (left, right) = plt.subplots(1, 2, figsize=(8.4, 3.9))
    times = np.linspace(plan.window.t0, plan.window.tf, 201)
    colours = {"sensor": "red", "actuator": "blue"}
    nominal = robust.get("nominal_trajectories")
    for j, role in enumerate(plan.roles):
        left.plot(*plan.path(plan.names[j]).position(times).T, "-", color=colours[role], lw=2,
                  label="robust" if j == 0 else None)
        if nominal is not None:
            path = Path(np.array(nominal["times"]), np.array(nominal["positions"][j]))
            left.plot(*path.position(times).T, "--", color=colours[role], lw=1.2, alpha=0.7,
                      label="nominal" if j == 0 else None)
    left.set(xlim=(0, 1), ylim=(0, 1), aspect="equal", xticks=[0, 0.5, 1], yticks=[0, 0.5, 1])
    left.legend(fontsize=8, loc="best")
    what = "loss against Psi*" if robust.get("relative") else "Psi"
    for key, style, name in (("per_sample", "o-", "robust"), ("nominal_per_sample", "s--", "nominal")):
        values = np.sort([np.nan if v is None else v for v in robust[key]])
        right.plot(np.arange(1, values.size + 1), values, style, ms=4, label=f"{name}: {robust['aggregate']} "
                   f"{robust['value' if name == 'robust' else 'nominal_value']:.4g}")
    right.set(xlabel="sample, sorted", ylabel=what + (f" (losing {robust['lose']})" if robust.get("lose") else ""))
    right.legend(fontsize=8)
    if title:
        fig.suptitle(textwrap.fill(_drawable(title), 100), fontsize=10)
    fig.tight_layout()
    if out is not None:
        storage.write_figure(out, fig)
        plt.close(fig)
    return fig
