"""The relaxed optimum as a picture: where the relaxation wants sensors to be, beside the design's paths."""

from __future__ import annotations

import textwrap

import numpy as np

from oed.core.geometry import Path
from oed.io import storage
from oed.plotting import _drawable, _figure, draw_paths


def plot_certificate(result, out=None, title: str = ""):
    """Two panels: the design's sensor paths, and the occupation density of the relaxed optimum of its certificate
    (sensor-time per unit area, log scale) with the paths over it; written to `out` if given."""
    from matplotlib.colors import LogNorm  # deferred, as in oed.plotting: matplotlib loads only to draw

    cert = result.certificate
    if cert is None or cert.density is None:
        raise ValueError("the result has no certificate with an occupation density (oed run --certify)")
    plan = result.plan
    times = np.linspace(plan.window.t0, plan.window.tf, 201)
    paths = [plan.path(n) for n, r in zip(plan.names, plan.roles) if r == "sensor"]
    given = [Path(np.array(p["times"]), np.array(p["points"])) for p in result.given.get("sensors", {}).values()]
    e1, e2 = (np.asarray(e) for e in cert.edges)
    area = np.outer(np.diff(e1), np.diff(e2))
    density = np.ma.masked_less_equal(cert.density / area, 0.0)
    fig = _figure(figsize=(11.5, 5))
    left, right = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    draw_paths(left, given + paths, "red", "sensors", times)
    left.set_title(f"the design: Psi_{cert.criterion} {cert.psi:.5g}", fontsize=9)
    if density.count():
        image = right.pcolormesh(e1, e2, density.T, cmap="magma_r", shading="flat",
                                 norm=LogNorm(vmin=max(density.min(), density.max() * 1e-4), vmax=density.max()))
        fig.colorbar(image, ax=right, label="relaxed occupation (sensor-time per unit area)")
    for j, path in enumerate(given + paths):  # thin, so that the density under them shows
        xy = path.position(times)
        right.plot(xy[:, 0], xy[:, 1], "--", color="tab:blue", lw=0.8, label="the design" if j == 0 else None)
    right.set_title(f"relaxed optimum (Psi_{cert.criterion} {cert.relaxed_psi:.5g} on cell centres); lower bound "
                    f"{cert.lower_bound:.5g}", fontsize=9)
    lower, upper = cert.grid.get("lower", [0, 0]), cert.grid.get("upper", [1, 1])
    for ax in (left, right):
        ax.set(xlim=(lower[0], upper[0]), ylim=(lower[1], upper[1]), xlabel="$x_1$", ylabel="$x_2$", aspect="equal")
        ax.legend(loc="upper right", fontsize=8)
    if title:
        fig.suptitle(textwrap.fill(_drawable(title), 110), fontsize=10)
    fig.subplots_adjust(left=0.06, right=0.97, bottom=0.1, top=0.85, wspace=0.25)
    if out is not None:

        storage.write_figure(out, fig)
    return fig
