"""`oed online`: one online experiment into a run folder, with a checkpoint after every segment.

    run = run_online(load_case("cases/fig10.toml"), "results/fig10", seed=3)   # or the path of the case file
    run = run_online(resume="results/fig10")        # continue an interrupted run

The case's [online] table and [design] table are checked first (every field,
before any solve: `oed.closedloop.experiment.build_experiment`). Then, in the run folder
(`oed.io.runs.RunFolder`: manifest, lock, refusal or --overwrite), the loop
(`oed.closedloop.loop.Loop`) sets up (the truth, the planner's NLP, the first plan) and runs segment by
segment. After setup and after every segment, `checkpoint/state.npz` holds
everything needed to continue (the case text, the seed, the measurements, the
estimates, the plans and the planner's warm start), written atomically, so a
run killed at any moment resumes from its last finished segment; `--resume DIR`
continues it and, for the same seed, reproduces the uninterrupted run (the
noise is a function of the sampling clock, the planner is rebuilt and warm
started exactly as it was; the first plan, the design `oed run` makes of the
case with its global phase, is in the checkpoint and never made again). The
first Ctrl-C (or SIGTERM) stops after the current segment, keeping everything;
the second at once (the last checkpoint stays).

What it writes: ``online.json`` (the summary `oed online --json` prints),
``online.npz`` (measurements, the model at theta_hat at them, the executed paths,
the estimates over time), ``online.png`` (the three panels of Figs. 9-11),
``manifest.json`` and ``checkpoint/``. The summary's keys: ``status`` ("done"
or "interrupted"), ``theta_true``, ``theta_hat``, ``covariance`` and
``standard_errors`` (final), ``segments`` (per segment ``t``, ``theta_hat``,
``covariance``, ``seconds`` split by stage, ``estimate`` and ``plan`` with their
solver's word, ``notes``), ``fim_true`` (the samples' information at theta_true)
and ``criteria_hifi`` (every criterion of it), ``timing``, ``plans``,
``first_plan`` (the first plan's record, `oed.closedloop.records.PlanRecord`, with the
global phase's landscape and which polish ran, and `robust`, the robust design's record, when the case
has `[design.robust]`: `OnlineRun.first_plan` reads it typed), and the settings.
"""

from __future__ import annotations

import json
import logging
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from oed.cases.case import Case, case_from_dict, load_case, parse_toml
from oed.cases.run_options import is_from_case
from oed.closedloop.experiment import FROM_CASE, build_experiment
from oed.closedloop.loop import Loop
from oed.closedloop.records import PlanRecord, Segment
from oed.closedloop.state import LoopState, OnlineResult
from oed.errors import InputError
from oed.io import storage
from oed.io.interrupt import stop_requests
from oed.io.runs import MANIFEST, RunFolder, sha256
from oed.plotting import plot_online
from oed.plugins import default_registry

log = logging.getLogger("oed")

CHECKPOINT = Path("checkpoint") / "state.npz"
FORMAT = 1  # of the checkpoint


@dataclass
class OnlineRun:
    summary: dict
    arrays: dict
    files: dict
    interrupted: bool
    already_complete: bool = False  # a --resume of a finished run: its saved results, nothing recomputed

    @property
    def first_plan(self) -> PlanRecord | None:
        """The first plan's record (online.json's `first_plan`): its criterion, and the global phase's
        `Landscape` (`oed.design.search`) when it ran; None in a run written before it was recorded."""
        data = self.summary.get("first_plan")
        return None if data is None else PlanRecord.from_dict(data)


def run_online(case: Case | str | Path | None = None, output: str | Path | None = None, *, seed: int | None = None,
               resume: str | Path | None = None, overwrite: bool = False, registry=None,
               command: list[str] | None = None, plot: bool = True,
               should_stop: Callable[[], bool] | None = None,
               on_segment: Callable[[Segment], None] | None = None, search=FROM_CASE) -> OnlineRun:
    """What `oed online` does (module docstring). `case` is a `oed.cases.case.Case` read by `oed.cases.case.load_case` (which
    keeps the text a checkpoint needs to resume) or its file's path. `should_stop()` is asked between segments
    besides Ctrl-C. `search`: the first plan's global phase, by default the case's `[design.search]` (as `oed
    run`); None: the planner's own starts only (`oed online --no-search`); a resumed run keeps its first plan."""
    registry = default_registry() if registry is None else registry
    if resume is not None:
        start = _resumed_start(case, output, seed, resume, registry, search)
        if isinstance(start, OnlineRun):  # a finished run: nothing to continue, no rebuild, the folder untouched
            return start
    else:
        start = _new_start(case, output, registry)
    experiment = build_experiment(start.case, registry, start.seed if resume is not None else seed,
                                  search)  # every field checked: nothing solved yet
    out = start.out
    folder = RunFolder(out, case_path=start.case_path, case_text=start.text,
                       command=command or ["oed", "online", start.case_path], overwrite=overwrite,
                       option="--resume" if resume is not None else "--output", resume=resume is not None)
    meta = {"format": FORMAT, "case_text": start.text, "case_name": start.case.name, "case_path": start.case_path,
            "seed": experiment.settings.seed, "strategy": experiment.strategy.name}
    with folder, stop_requests() as stop:
        loop = _started_loop(experiment, start, out, folder, meta)
        while not loop.done and not (stop() or (should_stop is not None and should_stop())):
            segment = loop.make_step()
            folder.wrote(write_checkpoint(out, meta, loop))
            if on_segment is not None:
                on_segment(segment)
        interrupted = not loop.done
        summary, result_arrays, files = _write_results(loop.result(), start.case, out, folder, plot, interrupted)
        folder.finish("interrupted" if interrupted else "done")
    if interrupted:
        log.warning(f"interrupted after {len(loop.segments)} segments; continue with: oed online --resume {out}")
    return OnlineRun(summary, result_arrays, files, interrupted)


@dataclass(frozen=True)
class _Start:
    """Where a run starts: its case (and text, path), its folder, its seed; a checkpoint's (state, arrays) when
    resumed."""

    case: Case
    text: str
    case_path: str
    out: Path
    seed: int | None = None
    state: tuple[dict, dict] | None = None


def _given_case(case, registry) -> Case | None:
    """The case given (a `Case` or its file's path), with its TOML text, which a checkpoint keeps."""
    loaded = case if case is None or isinstance(case, Case) else load_case(case, registry)
    if loaded is not None and not loaded.text:
        raise InputError("case", f"the case {loaded.name!r} comes without its TOML text, which the checkpoint "
                         "keeps to resume: read it with oed.cases.case.load_case")
    return loaded


def _new_start(case, output, registry) -> _Start:
    given = _given_case(case, registry)
    if given is None:
        raise InputError("case", "give a case file (CASE.toml), or --resume DIR to continue a run")
    out = Path(output) if output is not None else Path("results") / given.name
    return _Start(given, given.text, str(given.path or given.name), out)


def _resumed_start(case, output, seed, resume, registry, search) -> "_Start | OnlineRun":
    """The run in `resume` to continue (its case and seed from the checkpoint), or its saved result when done."""
    if output is not None:
        raise InputError("--output", "a resumed run writes into its own folder (--resume DIR); leave -o out")
    out = Path(resume)
    if not is_from_case(search):
        raise InputError("--no-search", f"the run in {out} has made its first plan (it is in the "
                         "checkpoint); a resumed run keeps it")
    finished = finished_run(out)
    if finished is not None:
        log.info(f"the run in {out} is complete (status done); nothing to resume")
        return finished
    meta, state, arrays = read_checkpoint(out)
    other = _given_case(case, registry)
    if other is not None and sha256(other.text) != sha256(meta["case_text"]):
        raise InputError("--resume", f"{out} holds a run of another version of the case (its text differs from "
                         f"{other.path or other.name}); resume without CASE, or start a new run")
    if seed is not None and seed != meta["seed"]:
        raise InputError("--seed", f"the run in {out} used seed {meta['seed']}; a resumed run keeps it")
    text = meta["case_text"]
    resumed = case_from_dict(parse_toml(text, meta["case_name"]), name=meta["case_name"], registry=registry)
    return _Start(resumed, text, str(meta["case_path"]), out, meta["seed"], (state, arrays))


def _started_loop(experiment, start: _Start, out: Path, folder: RunFolder, meta: dict) -> Loop:
    """The loop set up (and its first checkpoint written), or restored from the checkpoint."""
    if start.state is None:
        loop = Loop(experiment)
        loop.setup()
        folder.wrote(write_checkpoint(out, meta, loop))
        return loop
    try:
        loop = Loop.restore(experiment, LoopState.from_record(*start.state))
    except InputError:
        raise
    except (KeyError, IndexError, TypeError, ValueError, AttributeError) as exc:
        raise InputError("--resume", f"the checkpoint {out / CHECKPOINT} is damaged: its state does not fit the "
                         f"run ({type(exc).__name__}: {exc}); start a new run") from None
    log.info(f"resumed after {len(loop.segments)} of {len(experiment.settings.boundaries) - 1} segments")
    return loop


def _write_results(result: OnlineResult, case: Case, out: Path, folder: RunFolder, plot: bool,
                   interrupted: bool) -> tuple[dict, dict, dict]:
    """online.json, online.npz (both or neither) and online.png: (summary, arrays, files)."""
    summary = {"case": case.name, "title": case.title, "status": "interrupted" if interrupted else "done",
               "interrupted": interrupted, **result.to_dict(), "run": folder.stamp()}
    files = {"json": out / "online.json", "npz": out / "online.npz"}
    if plot:
        files["png"] = out / "online.png"
        plot_online(summary, result.arrays, files["png"], title=case.title)
    summary["files"] = {k: str(v) for k, v in files.items()}
    storage.write_group({files["npz"]: storage.npz_bytes(**result.arrays),  # both or neither
                         files["json"]: storage.json_bytes(summary)})
    folder.wrote(*files.values())
    return summary, result.arrays, files


def write_checkpoint(folder: Path, meta: dict, loop: Loop) -> Path:
    """Everything to continue, in one file written atomically (a reader sees the old one or the new one)."""
    state, arrays = loop.checkpoint().to_record()
    document = {"meta": meta, "state": state}
    return storage.write_npz(folder / CHECKPOINT, _state=np.array(storage.dumps(document)), **arrays)


#: what a checkpoint's meta must hold, and of which type
META_TYPES = {"case_text": str, "case_name": str, "case_path": str, "seed": int}


def read_checkpoint(folder: Path) -> tuple[dict, dict, dict]:
    """(meta, state, arrays) of a run folder's checkpoint; a missing, truncated, corrupted or empty one is an
    InputError naming the file (exit 2)."""
    path = Path(folder) / CHECKPOINT
    if not Path(folder).is_dir():
        raise InputError("--resume", f"{folder} is not a run folder (no such folder)")
    if not path.exists():
        raise InputError("--resume", f"{folder} holds no checkpoint ({CHECKPOINT}): nothing to resume")
    try:
        if path.stat().st_size == 0:
            raise ValueError("the file is empty")
        arrays = _load_npz(path)  # reads (and CRC-checks) every member
        document = json.loads(str(arrays.pop("_state")))
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile, zlib.error) as exc:
        raise InputError("--resume", f"cannot read the checkpoint {path}: it is damaged or truncated "
                         f"({type(exc).__name__}: {exc}); start a new run") from None
    meta = document.get("meta") if isinstance(document, dict) else None
    if not isinstance(meta, dict) or not isinstance(document.get("state"), dict):
        raise InputError("--resume", f"the checkpoint {path} is damaged: it holds no run state")
    if meta.get("format") != FORMAT:
        raise InputError("--resume", f"{path} is a checkpoint of format {meta.get('format')}, this oed reads {FORMAT}")
    for key, kind in META_TYPES.items():
        if not isinstance(meta.get(key), kind) or isinstance(meta.get(key), bool):
            raise InputError("--resume", f"the checkpoint {path} is damaged: its {key} is missing or not a {kind.__name__}")
    return meta, document["state"], arrays


def finished_run(folder: Path) -> OnlineRun | None:
    """The saved result of a completed run in `folder` (its manifest says done), None if it is not one."""
    try:
        manifest = json.loads((Path(folder) / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(manifest, dict) or manifest.get("status") != "done":
        return None
    files = {"json": Path(folder) / "online.json", "npz": Path(folder) / "online.npz"}
    try:
        summary = json.loads(files["json"].read_text())
        arrays = _load_npz(files["npz"])
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile, zlib.error) as exc:
        raise InputError("--resume", f"the run in {folder} is complete, but its results cannot be read "
                         f"({type(exc).__name__}: {exc}); start a new run with --overwrite") from None
    if (Path(folder) / "online.png").exists():
        files["png"] = Path(folder) / "online.png"
    return OnlineRun(summary, arrays, files, False, already_complete=True)


def _load_npz(path: Path) -> dict:
    """Every array of an npz file, read at once; the file is closed even when numpy fails to read it."""
    with open(path, "rb") as f, np.load(f, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}
