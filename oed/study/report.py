"""A study's table and plot: study.json, study.csv (full precision), study.md, and the criterion against the
swept values (one axis: a line; two axes combined as a product: lines and a heat map)."""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from oed.io import storage
from oed.study.fields import label
from oed.study.spec import Study


def _axis_names(rows: list[dict]) -> list[str]:
    names: list[str] = []
    for row in rows:
        names += [k for k in row["values"] if k not in names]
    return names


def _criteria_names(rows: list[dict]) -> list[str]:
    names: list[str] = []
    for row in rows:
        names += [k for k in row["criteria_hifi"] if k not in names]
    return names


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}" if math.isfinite(value) else ""
    return label(value)


def _csv_cell(value) -> str:
    """Full precision: the CSV is for further work."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ""
    if isinstance(value, (list, dict)):
        return storage.dumps(value, separators=(",", ":"))
    return str(value) if not isinstance(value, bool) else label(value)


def criterion_value(row: dict) -> float:
    """The row's own criterion at high fidelity; NaN where it failed or M is singular."""
    value = row["criteria_hifi"].get(row["criterion"])
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else math.nan


def table_json(rows: list[dict]) -> str:
    """`{"rows": [...]}` as strict JSON (non-finite numbers as null)."""
    return storage.dumps({"rows": rows})


def write_table(study: Study, rows: list[dict], out: Path) -> list[Path]:
    """study.json, study.csv and study.md in `out`: one row per task."""
    axes = (["base"] if len(study.bases) > 1 else []) + [a.name for a in study.axes]
    criteria = _criteria_names(rows)
    paths = [out / "study.json", out / "study.csv", out / "study.md"]
    document = {"study": study.name, "title": study.title, "command": study.command, "axes": axes, "rows": rows}
    storage.write_text(paths[0], storage.dumps(document, indent=1) + "\n")

    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    published = any("published" in r for r in rows)
    writer.writerow(["task", *axes, "status", "criterion", "value_hifi", *[f"{c}_hifi" for c in criteria],
                     *(["published"] if published else []), "seconds", "results", "error"])
    for row in rows:
        writer.writerow([row["task"], *[_csv_cell(row["values"].get(a)) for a in axes], row["status"],
                         row["criterion"], _csv_cell(criterion_value(row)),
                         *[_csv_cell(row["criteria_hifi"].get(c)) for c in criteria],
                         *([_csv_cell(row.get("published"))] if published else []), row["seconds"], row["results"],
                         row.get("error", "")])
    storage.write_text(paths[1], buffer.getvalue())
    storage.write_text(paths[2], markdown_table(study, rows, axes, out))
    return paths


def markdown_table(study: Study, rows: list[dict], axes: list[str] | None = None, out: Path | None = None) -> str:
    """The table for reading: the swept values, the status, the criterion at high fidelity, the time."""
    axes = axes if axes is not None else _axis_names(rows)
    names = sorted({r["criterion"] for r in rows})
    header = f"Psi_{names[0]} (hifi)" if len(names) == 1 else "Psi (hifi)"
    published = ["published"] if any("published" in r for r in rows) else []  # the sources' values, beside ours
    lines = [f"| {' | '.join(['task', *axes, 'status', header, *published, 'seconds', 'results'])} |",
             "|" + "---|" * (len(axes) + 5 + len(published))]
    for row in rows:
        value = _cell(criterion_value(row)) + ("" if len(names) == 1 else f" ({row['criterion']})")
        status = row["status"] + (f": {row['error']}" if row.get("error") else "")
        results = row["results"]
        if out is not None:
            results = os.path.relpath(results, out)
        cells = [row["task"], *[_cell(row["values"].get(a)) for a in axes], status.replace("|", "/"), value,
                 *[_cell(row.get("published")) for _ in published], f"{row['seconds']:.2f}", results]
        lines.append(f"| {' | '.join(cells)} |")
    return "\n".join(lines) + "\n"


def plot_study(study: Study, rows: list[dict], out: Path) -> Path | None:
    """The criterion at high fidelity against the swept value (one axis), or lines and a heat map (two axes,
    combined as a product). Returns None, drawing nothing, for other sweeps."""
    from matplotlib.figure import Figure  # deferred: matplotlib, for the plot only

    axes = study.plot_axes
    if study.combine == "zip" and len(study.axes) > 1:  # zipped axes move together: draw against the first
        axes = [study.axes[0].name] + (["base"] if len(study.bases) > 1 else [])
    if not rows or not 1 <= len(axes) <= 2:
        return None
    names = sorted({r["criterion"] for r in rows})
    ylabel = (f"Psi_{names[0]}" if len(names) == 1 else "Psi") + " (high fidelity)"
    x_name = axes[0]
    x_values = _values_in_order(rows, x_name)
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in x_values)
    x_pos = {_key(v): (float(v) if numeric else i) for i, v in enumerate(x_values)}
    groups = _values_in_order(rows, axes[1]) if len(axes) == 2 else [None]

    by_values = {(_key(r["values"].get(x_name)), _key(r["values"].get(axes[1])) if len(axes) == 2 else _key(None)):
                 criterion_value(r) for r in rows}

    def value_at(x, g) -> float:  # NaN: failed, or not run (an interrupted study)
        return by_values.get((_key(x), _key(g)), math.nan)

    fig = Figure(figsize=(11, 4.5) if len(axes) == 2 else (6, 4.5), layout="constrained")
    ax = fig.add_subplot(1, 2 if len(axes) == 2 else 1, 1)
    for g in groups:
        ys = [value_at(x, g) for x in x_values]
        ax.plot([x_pos[_key(x)] for x in x_values], ys, "o-", label=None if g is None else f"{axes[1]} = {label(g)}")
    ax.set_xlabel(x_name + (" (zipped with " + ", ".join(a.name for a in study.axes[1:]) + ")"
                            if study.combine == "zip" and len(study.axes) > 1 else ""))
    ax.set_ylabel(ylabel)
    if not numeric:
        ax.set_xticks(range(len(x_values)), [label(v) for v in x_values])
    if len(axes) == 2:
        ax.legend(fontsize="small")
    ax.grid(alpha=0.3)
    if len(axes) == 2:
        grid = np.array([[value_at(x, g) for x in x_values] for g in groups])
        heat = fig.add_subplot(1, 2, 2)
        image = heat.imshow(grid, origin="lower", aspect="auto", cmap="viridis_r")
        heat.set_xticks(range(len(x_values)), [label(v) for v in x_values])
        heat.set_yticks(range(len(groups)), [label(g) for g in groups])
        heat.set_xlabel(x_name)
        heat.set_ylabel(axes[1])
        finite = grid[np.isfinite(grid)]
        middle = (finite.min() + finite.max()) / 2 if finite.size else 0.0
        for (i, j), v in np.ndenumerate(grid):
            heat.text(j, i, "n/a" if not math.isfinite(v) else f"{v:.3g}", ha="center", va="center",
                      fontsize="small", color="white" if math.isfinite(v) and v > middle else "black")
        fig.colorbar(image, ax=heat, label=ylabel)
    fig.suptitle(study.title)
    storage.write_figure(out, fig, dpi=110)
    return out


def _key(value) -> str:
    return storage.dumps(value, sort_keys=True)


def _values_in_order(rows: list[dict], name: str) -> list:
    seen: dict[str, Any] = {}
    for row in rows:
        value = row["values"].get(name)
        seen.setdefault(_key(value), value)
    return list(seen.values())
