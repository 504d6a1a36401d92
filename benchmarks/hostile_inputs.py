"""A catalogue of hostile inputs and situations, each run as an `oed` subprocess with a time limit.

    python benchmarks/hostile_inputs.py [--fuzz 40] [--timeout 120] [--jobs 2]

Prints one line per input that was not handled cleanly and, last, "N handled cleanly of M". Handled
cleanly means: the process ended within the time limit with exit status 0, 1, 2 or 130 (or the one the
entry expects); no traceback and no Python warning on stderr; a failure is one line "oed: ..." on stderr
(progress lines "[oed] ..." aside); no message shows a numpy repr (np.float64(...)); no temporary file is
left in the entry's folder; and the entry's own check holds (the field it must name, the folder it must
leave alone, ...).

The catalogue: the inputs of the second reliability round (damaged checkpoints, closed pipes, unbounded
online sizes, FIFOs and devices as case files, huge files and text, time steps far beyond the stated
accuracy, stray keys, the simulator's memory, output paths under a file, internal arguments, a malformed
study, a finished run resumed, a busy folder), a set of older ones (missing, binary, nested, control
characters, extreme sigma), and `--fuzz` cases of the fuzz suite's generator (tests/test_fuzz.py: mutated
and stretched case files for evaluate, plot and run). A grid the fuzzing makes huge is refused by
OED_MEMORY_LIMIT = 64MiB, as in the fuzz suite.

The third round's inputs (`third_round_inputs`): unbounded global-phase starts and segments, FEM sizes refused
before meshing, Triangle's area bound, FEM coefficients and mesh files (a FIFO, a relative path), model plugins
that break their contract (installed from tests/plugin_broken), the API called with arguments of the wrong kind,
and the cost of many online segments. `--select TEXT` runs only the inputs whose name contains TEXT.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
ENV = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MPLBACKEND="Agg", PYTHONWARNINGS="default")

CASE = """\
title = "hostile base"
[model]
name = "diffusion2d"
theta = [0.1, 0.6, 0.8]
[grid]
nx = 8
nt = 10
[horizon]
tf = 1.0
[[sensors]]
name = "s1"
static = [0.1, 0.1]
sigma = 1e-3
[[sensors]]
name = "s2"
static = [0.1, 0.9]
sigma = 1e-3
[design.planner]
nfe = 4
ncp = 1
starts = 1
[online]
theta_true = [0.15, 0.5, 0.7]
replan_every = 0.5
sample_every = 0.1
[online.simulator]
grid = {nx = 11, nt = 20}
"""


@dataclass
class Entry:
    name: str
    argv: list[str]
    codes: tuple[int, ...] = (0, 1, 2, 130)
    check: Callable[["Outcome"], str] | None = None  # returns what is wrong, "" if nothing
    before: Callable[[Path], object] | None = None  # prepares the situation (returns something to release)
    pipe_closed: bool = False
    env: dict = field(default_factory=dict)
    stop_after: float | None = None  # stopped after this many seconds, as expected; judged by `check` alone
    program: list[str] = field(default_factory=lambda: ["-m", "oed.cli"])  # what python runs, argv after it
    drive: Callable[[list[str], Path, dict, float], tuple[int | None, str, str]] | None = None  # runs it itself


@dataclass
class Outcome:
    code: int | None
    out: str
    err: str
    seconds: float
    folder: Path


def case_file(folder: Path, text: str = CASE, name: str = "case.toml", **replacements) -> Path:
    for old, new in replacements.items():
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    path = folder / name
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    return path


def names_field(field_name: str) -> Callable[[Outcome], str]:
    def check(o: Outcome) -> str:
        return "" if f"oed: error: {field_name}" in o.err else f"does not name {field_name}: {o.err.strip()[:200]}"
    return check


def all_of(*checks) -> Callable[[Outcome], str]:
    def check(o: Outcome) -> str:
        return next((w for w in (c(o) for c in checks) if w), "")
    return check


def no_folder(path: Path) -> Callable[[Outcome], str]:
    return lambda o: f"left {path}" if path.exists() else ""


def catalogue(work: Path, fuzz: int) -> list[Entry]:
    entries: list[Entry] = []

    def folder(name: str) -> Path:
        path = work / name
        path.mkdir()
        return path

    def add(name, argv_of, **options):
        where = folder(name)
        entries.append(Entry(name, argv_of(where), **options))
        return where

    first_round_io(work, add)
    first_round_messages(work, add)
    first_run(work, add)
    third_round_inputs(work, add)
    older_categories(add)
    third_round_io(work, add)  # output folders, full disks, signals, studies: their own section below

    # -- the fuzz suite's generator ---------------------------------------------------------------------------
    from test_fuzz import generate

    for k, command, text in generate(fuzz, 20240611):
        def argv(where, command=command, text=text):
            path = case_file(where, text=text)
            return {"evaluate": ["evaluate", str(path), "--json"], "plot": ["plot", str(path), "-o", str(where / "p.png")],
                    "run": ["run", str(path), "-q", "--json", "-o", str(where / "out")]}[command]
        add(f"fuzz-{k}-{command}", argv, env={"OED_MEMORY_LIMIT": "64MiB"})
    return entries


def first_round_io(work: Path, add) -> None:
    """Damaged checkpoints, closed pipes, and inputs that could hang (item 1, 2)."""
    # -- item 1: damaged checkpoints, closed pipes ---------------------------------------------------------
    finished = work / "finished"
    for damage in ("truncated", "bytes-changed", "empty"):
        def argv(where, damage=damage):
            run = where / "run"
            (run / "checkpoint").mkdir(parents=True)
            data = bytearray((finished / "checkpoint" / "state.npz").read_bytes())
            if damage == "truncated":
                data = data[: len(data) // 3]
            elif damage == "bytes-changed":
                data[len(data) // 2: len(data) // 2 + 8] = b"\xff" * 8
            else:
                data = b""
            (run / "checkpoint" / "state.npz").write_bytes(bytes(data))
            return ["online", "--resume", str(run)]
        add(f"resume-{damage}-checkpoint", argv, codes=(2,),
            check=lambda o: "" if "state.npz" in o.err else f"does not name the file: {o.err.strip()[:200]}")
    add("evaluate-json-closed-pipe", lambda w: ["evaluate", str(case_file(w)), "--json"], codes=(1,),
        pipe_closed=True)
    add("study-check-closed-pipe", lambda w: ["study", str(ROOT / "cases/studies/fig2a_speed_sensors.toml"),
                                              "--check"], codes=(1,), pipe_closed=True)

    # -- item 2: hangs ----------------------------------------------------------------------------------------
    for key, old, value in (("replan_every", "replan_every = 0.5", "1e-9"), ("replan_every", "replan_every = 0.5", "1e-5"),
                            ("sample_every", "sample_every = 0.1", "1e-9")):
        add(f"online-{key}-{value}", lambda w, old=old, key=key, value=value:
            ["online", str(case_file(w, **{old: f"{key} = {value}"})), "-o", str(w / "out")], codes=(2,),
            check=all_of(names_field(f"online.{key}: must lie in"), no_folder(work / f"online-{key}-{value}" / "out")))
    times = ", ".join(f"{k / 5000:g}" for k in range(1, 5000))
    add("online-5000-replan-times", lambda w: ["online", str(case_file(
        w, **{"replan_every = 0.5": f"replan_times = [{times}]"}))], codes=(2,), check=names_field("online.replan_times"))

    def fifo(where):
        os.mkfifo(where / "case.toml")
        return ["evaluate", str(where / "case.toml")]
    add("fifo-as-case", fifo, codes=(2,), check=lambda o: "" if "regular file" in o.err else o.err[:200])
    add("dev-zero-as-case", lambda w: ["evaluate", "/dev/zero"], codes=(2,))
    add("dev-zero-as-run-case", lambda w: ["run", "/dev/zero", "-o", str(w / "out")], codes=(2,))
    add("folder-as-case", lambda w: ["evaluate", str(w)], codes=(2,))
    add("two-megabyte-case", lambda w: ["evaluate", str(case_file(w, text=CASE + "# pad\n" * 400_000))], codes=(2,),
        check=lambda o: "" if "1 MiB" in o.err else o.err[:200])
    add("plot-200k-title", lambda w: ["plot", str(case_file(w, **{'"hostile base"': '"' + "T" * 200_000 + '"'})),
                                      "-o", str(w / "p.png")], codes=(2,), check=names_field("title"))
    add("200k-sensor-name", lambda w: ["evaluate", str(case_file(w, **{'"s1"': '"' + "n" * 200_000 + '"'}))],
        codes=(2,), check=names_field("sensors[0].name"))


def first_round_messages(work: Path, add) -> None:
    """What would be silently wrong, and messages that must name their field (items 3, 4)."""
    # -- item 3: silently wrong -----------------------------------------------------------------------------
    add("tf-1e6-nt-40", lambda w: ["evaluate", str(case_file(w, **{"tf = 1.0": "tf = 1e6", "nt = 10": "nt = 40"}))],
        codes=(2,), check=names_field("horizon.tf, grid.nt"))
    add("nominal-beside-theta", lambda w: ["evaluate", str(case_file(
        w, **{"theta = [0.1, 0.6, 0.8]\n": "theta = [0.1, 0.6, 0.8]\nnominal = [0.2, 0.6, 0.8]\n"}))], codes=(2,),
        check=names_field("model.nominal"))
    add("nx-in-model-and-grid", lambda w: ["evaluate", str(case_file(
        w, **{"theta = [0.1, 0.6, 0.8]\n": "theta = [0.1, 0.6, 0.8]\nnx = 9\n"}))], codes=(2,),
        check=names_field("grid.nx"))
    add("stray-online-key", lambda w: ["online", str(case_file(w, **{"sample_every = 0.1": "sample_every = 0.1\n"
                                                                                          "samples = 3"}))],
        codes=(2,), check=names_field("online.samples"))

    # -- item 4: messages ----------------------------------------------------------------------------------
    add("simulator-grid-nx-100000", lambda w: ["online", str(case_file(
        w, **{"grid = {nx = 11, nt = 20}": "grid = {nx = 100000}"})), "-o", str(w / "out")], codes=(2,),
        check=names_field("online.simulator.grid.nx"))

    def under_file(where):
        (where / "FILE").write_text("")
        return ["plot", str(case_file(where)), "-o", str(where / "FILE" / "x.png")]
    add("plot-output-under-a-file", under_file, codes=(2,),
        check=lambda o: "" if "is a file, not a folder" in o.err else o.err[:200])
    add("design-window-numbers", lambda w: ["run", str(case_file(w, text=CASE + "[design]\nwindow = [0.5, 0.25]\n")),
                                            "-o", str(w / "out")], codes=(2,),
        check=lambda o: "" if "got [0.5, 0.25]" in o.err else o.err[:200])
    for table in ("simulator", "estimator"):
        text = CASE + ("bogus = 1\n" if table == "simulator" else "[online.estimator]\nbogus = 1\n")
        add(f"{table}-unknown-option", lambda w, text=text: ["online", str(case_file(w, text=text))], codes=(2,),
            check=lambda o: "lists an internal argument" if any(f" {k}," in o.err + "," or f" {k}\n" in o.err
                                                                for k in ("theta0", "horizon", "seed", "sample_every"))
            else "")

    def bad_study(where):
        (where / "study.toml").write_text("base = [\n")
        return ["study", str(where / "study.toml"), "--check"]
    add("malformed-study", bad_study, codes=(2,),
        check=lambda o: "" if o.err.count(str(o.folder / "study.toml")) == 1 else "path not named once: " + o.err[:300])


def first_run(work: Path, add) -> None:
    """A first run: a plot without -o, resuming a finished run, a busy folder (item 5)."""
    finished = work / "finished"

    # -- item 5: a first run ---------------------------------------------------------------------------------
    def plot_here(where):
        return ["plot", str(case_file(where))]
    add("plot-without-output", plot_here, codes=(0,),
        check=lambda o: "" if str(o.folder / "oed-plot.png") in o.out else "does not say where: " + o.out[:200])

    def finished_copy(where):
        import shutil

        shutil.copytree(finished, where / "run")
        return ["online", "--resume", str(where / "run")]
    add("resume-finished-run", finished_copy, codes=(0,),
        check=lambda o: "" if ("complete" in o.err and (o.folder / "run" / "manifest.json").read_bytes()
                               == (finished / "manifest.json").read_bytes()) else "rebuilt or rewrote: " + o.err[:200])

    def busy(where):
        (where / "out").mkdir()
        fd = os.open(where / "out" / ".oed.lock", os.O_CREAT | os.O_RDWR)
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return fd
    add("run-into-busy-folder", lambda w: ["run", str(case_file(w)), "-o", str(w / "out")], codes=(2,),
        before=busy, check=lambda o: "" if "another run" in o.err else o.err[:200])


def older_categories(add) -> None:
    """Missing, binary, deeply nested cases; control characters; absurd numbers."""
    add("missing-case", lambda w: ["evaluate", str(w / "nothing.toml")], codes=(2,))
    add("binary-case", lambda w: ["evaluate", str((w / "c.toml").write_bytes(b"\xff\xfe\x00") and w / "c.toml")],
        codes=(2,))
    add("nested-5000", lambda w: ["evaluate", str(case_file(w, text="a = " + "[" * 5000 + "]" * 5000 + "\n"))],
        codes=(2,))
    add("control-characters-title", lambda w: ["evaluate", str(case_file(w, **{'"hostile base"': '"\\u001b[2J"'}))],
        check=lambda o: "escape printed" if "\x1b" in o.out + o.err else "")
    add("sigma-1e300", lambda w: ["evaluate", str(case_file(w, **{"sigma = 1e-3\n[[sensors]]": "sigma = 1e300\n[[sensors]]"}))],
        codes=(2,), check=names_field("sensors[0].sigma"))
    add("negative-nx", lambda w: ["evaluate", str(case_file(w, **{"nx = 8": "nx = -8"}))], codes=(2,))
    add("resume-not-a-folder", lambda w: ["online", "--resume", str(w / "none")], codes=(2,))


# -- the third round: inputs (case fields, FEM geometry, plugins that break their contract, the API) --------------

FIG2A = (ROOT / "cases" / "fig2a.toml").read_text(encoding="utf-8")
OPTIMIZE_PLANNER = '[design.planner]\nname = "reduced_space"\nsegments = 4\nmax_iter = 50\nstarts = 1\n'


FEM_TRIANGLE = """\
title = "hostile fem triangle"
[model]
name = "fem"
domain = "polygon"
polygon = [[0.0, 0.0], [1.0, 0.0], [0.5, 0.9]]
mesher = "triangle"
element = "P1"
h = 0.015
nt = 4
[horizon]
tf = 1.0
[[sensors]]
name = "s1"
static = [0.5, 0.3]
"""


def triangles_at_least(count: int) -> Callable[[Outcome], str]:
    def check(o: Outcome) -> str:
        try:
            got = int(json.loads(o.out)["discretization"].split("triangles=")[1].split(",")[0])
        except (ValueError, KeyError, IndexError, AttributeError):
            return f"no triangle count in the output: {o.out[:200]}"
        return "" if got >= count else f"{got} triangles, fewer than the area bound allows ({count})"
    return check


def plugin_site(where: Path, entry_point: str) -> dict:
    """The environment of a process in which `entry_point` ("name = module", a module of tests/plugin_broken) is
    an installed plugin of group oed: a dist-info folder on PYTHONPATH."""
    info = where / "site" / "oed_hostile_plugin-0.0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: oed-hostile-plugin\nVersion: 0.0.1\n")
    (info / "entry_points.txt").write_text(f"[oed]\n{entry_point}\n")
    return {"PYTHONPATH": os.pathsep.join([str(where / "site"), str(ROOT / "tests" / "plugin_broken")])}


def api_call(call: str) -> list[str]:
    """argv of a Python process that makes one call of the API, an InputError reported as the command line does."""
    return ["-c", "import sys, numpy as np, oed\nfrom oed.errors import InputError\ntry:\n    " + call
            + "\nexcept InputError as exc:\n    print(f'oed: error: {exc}', file=sys.stderr)\n    sys.exit(2)\n"]


def third_round_inputs(work: Path, add) -> None:
    """The third hostile round's inputs: each refused in one line naming its field (exit 2), or handled right."""
    add("run-starts-1e7", lambda w: ["run", str(case_file(w)), "--starts", "10000000", "-o", str(w / "out")],
        codes=(2,), check=names_field("design.search.starts: must be an integer in [1, "))
    add("search-segments-3000", lambda w: ["run", str(case_file(w, text=FIG2A + "[design.search]\nsegments = 3000\n")),
                                           "-o", str(w / "out")], codes=(2,),
        check=all_of(names_field("design.search.segments"),
                     lambda o: "" if o.seconds < 30 else f"refused after {o.seconds:.0f} s, not before allocating"))
    planner = '[design.planner]\nname = "reduced_space"\nsegments = 100000\n'
    add("reduced-space-segments-100000", lambda w: ["run", str(case_file(w, text=FIG2A + planner)), "--no-search",
                                                    "-o", str(w / "out")], codes=(2,),
        check=names_field("design.planner.segments"))
    # model plugins that break the contract: one line naming the plugin (exit 1), never a traceback or exit 0
    for how, says in (("nan", "non-finite g"), ("shape", "returned g of shape"), ("transposed", "returned g of shape"),
                      ("dict", "must return oed.core.model.FieldValues"), ("raises", "solve raised KeyError")):
        for command in ("evaluate", "run"):
            name = f"plugin-{how}-{command}"
            env = plugin_site(work / "sites" / name, "contract = oed_broken_plugin.contract")
            text = CASE.replace('name = "diffusion2d"', f'name = "{how}2d"')
            add(name, lambda w, text=text, command=command: [command, str(case_file(w, text=text)), "--no-search",
                                                             "-o", str(w / "out")] if command == "run" else
                [command, str(case_file(w, text=text))], codes=(1,), env=env,
                check=lambda o, how=how, says=says: "" if f"model '{how}2d'" in o.err and says in o.err
                else f"does not name the plugin and the fault: {o.err.strip()[:200]}")
    # a third-party plugin whose module fails to import: a case that does not use it runs (one warning)
    name = "plugin-import-fails-evaluate"
    add(name, lambda w: ["evaluate", str(case_file(w))], codes=(0,),
        env=plugin_site(work / "sites" / name, "broken_import = oed_broken_plugin.import_fails"),
        check=lambda o: "" if o.err.count("broken_import") == 1 else f"not one warning: {o.err.strip()[:300]}")
    # the API: arguments of the wrong kind named; a path where a case is meant read as the case file
    for name, call, field_name in (("api-evaluate-none", "oed.evaluate(None)", "case"),
                                   ("api-parse-case-none", "oed.parse_case(None)", "text"),
                                   ("api-solution-nan-point", "oed.load_case('case.toml').solve().evaluate("
                                    "np.array([[np.nan, 0.5]]), np.array([0.5]))", "x"),
                                   ("api-solution-3-columns", "oed.load_case('case.toml').solve().evaluate("
                                    "np.array([[0.5, 0.5, 0.5]]), np.array([0.5]))", "x")):
        add(name, lambda w, call=call: (case_file(w), api_call(call))[1], codes=(2,), check=names_field(field_name))
    add("api-optimize-path-shows-progress", lambda w: api_call(
        f"oed.optimize({str(case_file(w, text=FIG2A + OPTIMIZE_PLANNER))!r}, search=None)"), codes=(0,),
        check=lambda o: "" if "[oed] start 1/1" in o.err else f"no progress line on stderr: {o.err.strip()[:200]}")

    def wrong_start(where):
        path = case_file(where, text=FIG2A + OPTIMIZE_PLANNER)
        return api_call(f"p = oed.design_problem({str(path)!r}); planner = oed.build_planner({str(path)!r}); "
                        "planner.setup(p); planner.make_step(p.theta, p.window, [np.zeros(3)] * 3)")
    add("api-make-step-start-of-3", wrong_start, codes=(2,), check=names_field("start_state[0]"))
    # the documented minimum replan_every = tf/1000 runs for minutes: it says so before the first segment
    add("online-replan-every-tf-1000", lambda w: ["online", str(case_file(w, **{"replan_every = 0.5": "replan_every = "
                                                                                 "0.001"})), "--no-plot", "-o",
                                                   str(w / "out")],
        stop_after=30, check=lambda o: "" if "[oed] online: 1000 segments" in o.err and "minutes" in o.err
        else f"no cost stated: {o.err.strip()[:200]}")
    # Triangle's area switch in fixed notation: h = 0.015 gives at least area / (sqrt(3)/4 h^2) = 2309 triangles
    add("fem-triangle-h-0.015", lambda w: ["evaluate", str(case_file(w, text=FEM_TRIANGLE)), "--json"], codes=(0,),
        check=triangles_at_least(2309))
    # FEM sizes refused by their memory estimate before the mesh is built (once: after 13-39 s of meshing)
    for name, old, new, field_name in (("fem-n-2000", 'domain = "polygon"', 'domain = "unit_square"\nn = 2000',
                                        "model.n"),
                                       ("fem-triangle-h-1e-6", "h = 0.015", "h = 1e-6", "model.h"),
                                       ("fem-grid-h-2e-3", 'mesher = "triangle"', 'mesher = "grid"', "model.h")):
        text = FEM_TRIANGLE.replace(old, new)
        if name == "fem-n-2000":
            text = "\n".join(line for line in text.splitlines() if not line.startswith(("polygon", "mesher", "h ")))
        elif name == "fem-grid-h-2e-3":
            text = text.replace("[[0.0, 0.0], [1.0, 0.0], [0.5, 0.9]]",
                                "[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]")
            text = text.replace("h = 0.015", "h = 2e-3").replace("nt = 4", "nt = 400").replace('"P1"', '"P2"')
        add(name, lambda w, text=text: ["evaluate", str(case_file(w, text=text))], codes=(2,),
            check=all_of(names_field(field_name), lambda o: "" if o.seconds < 20 else
                         f"refused after {o.seconds:.0f} s: the mesh was built before the estimate"))
    add("fem-reaction-1e308", lambda w: ["evaluate", str(case_file(w, text=FEM_TRIANGLE.replace("nt = 4", "nt = 4\n"
                                                                                                "reaction = 1e308")))],
        codes=(2,), check=names_field("model.reaction: must be a finite number >= -1000000.0 and <= 1000000.0"))
    file_case = FEM_TRIANGLE.replace('domain = "polygon"', 'domain = "file"\nmesh_file = "mesh.vtk"')
    for line in ("h = 0.015\n", 'mesher = "triangle"\n', "polygon = [[0.0, 0.0], [1.0, 0.0], [0.5, 0.9]]\n"):
        file_case = file_case.replace(line, "")

    def fifo_mesh(where):
        os.mkfifo(where / "mesh.vtk")
        return ["evaluate", str(case_file(where, text=file_case))]
    add("fem-mesh-file-fifo", fifo_mesh, codes=(2,), check=names_field("model.mesh_file: cannot read"))

    def relative_mesh(where):  # the case in case/, the mesh beside it, the command run from the entry's folder
        import meshio

        (where / "case").mkdir()
        meshio.write(where / "case" / "mesh.vtk", meshio.Mesh([[0, 0, 0], [1, 0, 0], [0.5, 0.9, 0]],
                                                              [("triangle", [[0, 1, 2]])]))
        return ["evaluate", str(case_file(where / "case", text=file_case))]
    add("fem-mesh-file-relative", relative_mesh, codes=(0,))


# == the third round: output folders, full disks, signals and studies ==========================================
# Signals are sent at a point the run announces (its first progress line: the global phase began) and then after
# the run's own processor time, never after a fixed wall time: fig2a with 1000 starts spends over 10 s of
# processor time in its global phase, so a signal 3 processor seconds into it lands inside, after its first local
# optimizations (the first imports scipy.optimize, about a second), loaded machine or not.

FULL_DISK = """
import errno, os, sys
from oed.cli import main
from oed.io import storage
after, real, count = int(sys.argv[1]), storage._write_data, []
def write(f, data):  # the disk fills after `after` writes: the next one is half written, then ENOSPC
    count.append(1)
    if len(count) > after:
        f.write(data[: len(data) // 2]); f.flush()
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    real(f, data)
storage._write_data = write
sys.exit(main(sys.argv[2:]))
"""


def files_of(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def helpers_of(pid: int) -> list[int]:
    try:
        return [int(k) for k in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def cpu_seconds(pid: int) -> float:
    """The processor time the process has used so far (user + system): a clock that a loaded machine slows as
    much as the process itself."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return math.inf


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] not in ("Z", "X")
    except OSError:
        return False


def signalled(plan: list[tuple[float, int]], seen: dict, at_start: bool = False):
    """A driver: start the command, wait for its first progress line, then send each (pause, signal) in turn;
    `seen["helpers"]` gets the run's child processes, `seen["alive"]` those still alive 20 s after it ended
    (then killed, so that their copies of its pipes close: the output is read by threads, never to their end).
    The first pause is in processor seconds of the run (from its first line, or with `at_start` from its start,
    while it still loads its modules), so that the signal lands at the same point of its work however loaded the
    machine is; the later ones are wall seconds (a person pressing Ctrl-C again)."""
    def drive(command, where, env, timeout):
        run = subprocess.Popen(command, cwd=where, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        first = "" if at_start else run.stderr.readline()
        seen["helpers"] = helpers_of(run.pid)
        out, err = [], []
        readers = [threading.Thread(target=lambda s=s, into=into: into.extend(s), daemon=True)
                   for s, into in ((run.stdout, out), (run.stderr, err))]
        for reader in readers:
            reader.start()
        for k, (pause, signum) in enumerate(plan):
            if k == 0:
                begin = cpu_seconds(run.pid)
                while cpu_seconds(run.pid) < begin + pause and run.poll() is None:
                    time.sleep(0.01)
            else:
                time.sleep(pause)
            run.send_signal(signum)
        try:
            run.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            run.kill()
            run.wait()
        deadline = time.monotonic() + 20
        while any(alive(k) for k in seen["helpers"]) and time.monotonic() < deadline:
            time.sleep(0.1)
        seen["alive"] = [k for k in seen["helpers"] if alive(k)]
        for k in seen["alive"]:  # this probe's own leftovers
            os.kill(k, signal.SIGKILL)
        for reader in readers:
            reader.join(30)
        return (None if run.returncode == -signal.SIGKILL and not any(s == signal.SIGKILL for _, s in plan)
                else run.returncode), "".join(out), first + "".join(err)
    return drive


def study_of(where: Path, base: str = "case.toml") -> Path:
    """A study of two evaluations over `base` in `where`."""
    path = where / "study.toml"
    path.write_text(f'base = "{base}"\ncommand = "evaluate"\n[sweep]\n"grid.nx" = [8, 9]\n')
    return path


def third_round_io(work: Path, add) -> None:
    output_folders(add)
    signals(add)
    studies(work, add)


def output_folders(add) -> None:
    """Empty, looping and dangling output folders; --overwrite on a disk that fills."""
    for command in ("run", "online", "study"):
        def empty(where, command=command):
            base = str(case_file(where))
            return [command, base if command != "study" else str(study_of(where)), "-o", ""]
        add(f"{command}-output-empty", empty, codes=(2,),
            check=all_of(names_field("--output: is empty"),
                         lambda o: "wrote into results/" if (o.folder / "results").exists() else ""))

    def loop(where):
        (where / "a").symlink_to(where / "b")
        (where / "b").symlink_to(where / "a")
        return ["run", str(case_file(where)), "-o", str(where / "a")]
    add("run-output-symlink-loop", loop, codes=(2,),
        check=lambda o: "" if "is a symbolic link loop" in o.err else o.err.strip()[:200])

    def dangling(where):
        (where / "link").symlink_to(where / "nowhere" / "x")
        return ["run", str(case_file(where)), "-o", str(where / "link" / "sub")]
    add("run-output-dangling-symlink", dangling, codes=(2,),
        check=lambda o: "" if "which does not exist" in o.err and "File exists" not in o.err else o.err.strip()[:200])

    # -- --overwrite on a full disk: the earlier results stay whole ---------------------------------------------
    for after in (0, 1, 3, 6):  # the new manifest, the start's file, design.json, the final manifest (of 7 writes)
        kept: dict = {}

        def earlier(where, kept=kept):
            subprocess.run([sys.executable, "-m", "oed.cli", "run", "--no-search", "-q", str(case_file(where)), "-o",
                            str(where / "out")], cwd=where, env=ENV, check=True, capture_output=True, timeout=600)
            kept.update(files_of(where / "out"))

        def intact(o, kept=kept):
            if "are unchanged" not in o.err:
                return "does not say the earlier results are unchanged: " + o.err.strip()[:200]
            return "" if files_of(o.folder / "out") == kept else "the earlier results changed"
        add(f"overwrite-full-disk-after-{after}-writes", lambda w, after=after:
            [str(after), "run", "--no-search", "-q", str(w / "case.toml"), "-o", str(w / "out"), "--overwrite"],
            codes=(1,), check=intact, before=earlier, program=["-c", FULL_DISK])


def signals(add) -> None:
    """SIGHUP, one and two Ctrl-C, kill -9 in the global phase: what is kept, and no helper outlives the run."""
    fig2a = str(ROOT / "cases" / "fig2a.toml")

    def run_in(where):
        return ["run", fig2a, "--starts", "1000", "-o", str(where / "out")]

    def manifest(o) -> dict:
        try:
            return json.loads((o.folder / "out" / "manifest.json").read_text())
        except (OSError, ValueError):
            return {}

    for name, plan, code, expect in (
            ("sighup-in-global-phase", [(3.0, signal.SIGHUP)], 130, "interrupted"),
            ("first-ctrl-c-in-global-phase", [(3.0, signal.SIGINT)], 130, "interrupted"),
            ("second-ctrl-c-0.3s-after", [(3.0, signal.SIGINT), (0.3, signal.SIGINT)], 130, None),
            ("second-ctrl-c-1s-after", [(3.0, signal.SIGINT), (1.0, signal.SIGINT)], 130, None),
            ("kill-9-in-global-phase", [(3.0, signal.SIGKILL)], -9, None)):
        seen: dict = {}

        def check(o, seen=seen, expect=expect, name=name):
            if not seen.get("helpers"):
                return "no figure helper was seen (nothing to check)"
            if seen.get("alive"):
                return f"the figure helper {seen['alive']} lives on after the run ended"
            status = manifest(o).get("status")
            if expect == "interrupted":  # the first signal: the global phase's best path so far is kept
                design = o.folder / "out" / "design.json"
                if status != "interrupted" or not design.exists():
                    return f"manifest {status!r}, design.json {'kept' if design.exists() else 'missing'}"
            elif name.startswith("second"):  # stopped at once (a line on stderr), or done with the first (stdout)
                last = o.err.strip().splitlines()[-1] if o.err.strip() else ""
                if not last.startswith("oed: interrupted") and "interrupted: the best of" not in o.out:
                    return f"no final line: {last[:200]!r}"
                if status not in (None, "interrupted"):
                    return f"manifest {status!r}"
            return ""
        add(name, run_in, codes=(code,), check=check, drive=signalled(plan, seen))

    add("ctrl-c-twice-while-starting", run_in, codes=(130,), drive=signalled(
        [(0.3, signal.SIGINT), (0.3, signal.SIGINT)], {}, at_start=True),
        check=lambda o: "" if o.err.strip().splitlines()[-1:] == ["oed: interrupted"] else o.err.strip()[-200:])


def studies(work: Path, add) -> None:
    """Studies whose base is a FIFO, /dev/zero or too big; --resume into an online run's folder."""
    def base_fifo(where):
        os.mkfifo(where / "fifo.toml")
        return ["study", str(study_of(where, "fifo.toml")), "--check"]
    add("study-base-fifo", base_fifo, codes=(2,), check=names_field("base"))
    add("study-base-dev-zero", lambda w: ["study", str(study_of(w, "/dev/zero")), "--check"], codes=(2,),
        check=names_field("base"))

    def big_base(where):
        case_file(where, text=CASE + "#" * 3_300_000 + "\n")
        return ["study", str(study_of(where)), "--check"]
    add("study-base-3.3MB", big_base, codes=(2,),
        check=all_of(names_field("base"), lambda o: "" if "1 MiB" in o.err else o.err.strip()[:200]))

    finished = work / "finished"

    def resume_into_online_folder(where):
        import shutil

        shutil.copytree(finished, where / "run")
        case_file(where)
        return ["study", str(study_of(where)), "--resume", "-o", str(where / "run")]
    add("study-resume-into-online-folder", resume_into_online_folder, codes=(2,),
        check=lambda o: "" if ("not of a study" in o.err and (o.folder / "run" / "manifest.json").read_bytes()
                               == (finished / "manifest.json").read_bytes()) else "manifest replaced: " + o.err[:200])
    add("montecarlo-help", lambda w: ["--help"], codes=(0,), program=["-m", "oed.study.montecarlo"],
        check=lambda o: "" if o.out.startswith("usage:") and "oed study" in o.out else o.out[:200])
    add("montecarlo-not-a-study-folder", lambda w: [str(w)], codes=(2,), program=["-m", "oed.study.montecarlo"])


def run_entry(entry: Entry, work: Path, timeout: float) -> tuple[Entry, str]:
    where = work / entry.name
    held = entry.before(where) if entry.before else None
    program = [] if entry.argv[:1] == ["-c"] else entry.program  # an API call: python -c
    command = [sys.executable, *program, *entry.argv]
    env = {**ENV, **entry.env}
    start = time.perf_counter()
    if entry.stop_after is not None:
        try:
            subprocess.run(command, capture_output=True, cwd=where, env=env, timeout=entry.stop_after)
            return entry, f"ended within {entry.stop_after:g} s"
        except subprocess.TimeoutExpired as exc:
            err = (exc.stderr or b"").decode(errors="replace")
            return entry, entry.check(Outcome(None, "", err, time.perf_counter() - start, where))
    try:
        if entry.drive is not None:
            code, out, err = entry.drive(command, where, env, timeout)
            if code is None:
                return entry, f"no answer within {timeout:g} s"
            done = subprocess.CompletedProcess(command, code, out, err)
        elif entry.pipe_closed:
            read, write = os.pipe()
            os.close(read)
            try:
                done = subprocess.run(command, stdout=write, stderr=subprocess.PIPE, text=True, cwd=where, env=env,
                                      timeout=timeout)
            finally:
                os.close(write)
            done.stdout = ""
        else:
            done = subprocess.run(command, capture_output=True, text=True, cwd=where, env=env, timeout=timeout)
    except subprocess.TimeoutExpired:
        return entry, f"no answer within {timeout:g} s"
    finally:
        if isinstance(held, int):
            os.close(held)
    outcome = Outcome(done.returncode, done.stdout, done.stderr, time.perf_counter() - start, where)
    return entry, verdict(entry, outcome)


def verdict(entry: Entry, o: Outcome) -> str:
    if o.code not in entry.codes:
        return f"exit {o.code}, expected {entry.codes}: {o.err.strip()[-300:]}"
    if "Traceback" in o.err:
        return "traceback: " + o.err.strip().splitlines()[-1][:300]
    if "Warning" in o.err:
        return "warning: " + next(line for line in o.err.splitlines() if "Warning" in line)[:300]
    if "np.float" in o.out + o.err or "np.int" in o.out + o.err:
        return "numpy repr in a message: " + o.err.strip()[:300]
    if o.code not in (0, 130) and o.code >= 0 and not entry.pipe_closed:  # (a negative code: killed by a signal)
        lines = [line for line in o.err.strip().splitlines() if not line.startswith("[oed]")]
        if len(lines) != 1 or not lines[0].startswith("oed: "):
            return f"not one line 'oed: ...' on stderr: {o.err.strip()[:300]}"
    left = [p for p in o.folder.rglob("*.tmp")]
    if left:
        return f"temporary files left: {left[:3]}"
    return entry.check(o) if entry.check else ""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fuzz", type=int, default=40, help="cases of the fuzz generator (default 40)")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds per input (default 120)")
    parser.add_argument("--jobs", type=int, default=2, help="inputs run at a time (default 2)")
    parser.add_argument("--select", default="", help="only the inputs whose name contains this text")
    parser.add_argument("--only", default="", help="only the entries whose names contain one of these "
                                                   "comma-separated words")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="oed-hostile-") as tmp:
        work = Path(tmp)
        (work / "base").mkdir()
        print("preparing: one finished online run of two segments (its checkpoint is damaged below) ...",
              file=sys.stderr, flush=True)
        subprocess.run([sys.executable, "-m", "oed.cli", "online", str(case_file(work / "base")), "-q", "--no-plot",
                        "-o", str(work / "finished")], check=True, env=ENV, capture_output=True, timeout=600)
        entries = [e for e in catalogue(work, args.fuzz) if args.select in e.name]
        if args.only:
            entries = [e for e in entries if any(w in e.name for w in args.only.split(","))]
        failures = []
        start = time.perf_counter()
        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            for k, (entry, wrong) in enumerate(pool.map(lambda e: run_entry(e, work, args.timeout), entries), 1):
                if wrong:
                    failures.append((entry.name, wrong))
                    print(f"NOT CLEAN {entry.name}: {wrong}", flush=True)
                if k % 10 == 0:
                    print(f"[{k}/{len(entries)}] {time.perf_counter() - start:.0f} s", file=sys.stderr, flush=True)
    print(f"{len(entries) - len(failures)} handled cleanly of {len(entries)}")
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
