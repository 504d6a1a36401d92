"""Running a study: its tasks on Dask, each one's files stored as it finishes, then the table and the plot.

The output folder is a run folder (`oed.io.runs.RunFolder`): a lock keeps a
second study out while one writes, and `manifest.json` lists every file the
study wrote. A folder that holds an earlier study's results is refused unless
`resume` (keep the tasks whose results are complete and intact, run the rest)
or `overwrite` (run every task; the new files are written beside the earlier
study's and replace them only when the study ends, so a failure leaves them).
"""

from __future__ import annotations

import math
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from oed.errors import InputError
from oed.io.progress import ProgressBar
from oed.io.runs import MANIFEST, RESULT_NAMES, RunFolder
from oed.study.cluster import client as dask_client
from oed.study.commands import COMMANDS
from oed.study.report import plot_study, write_table
from oed.study.spec import Study
from oed.study.store import MARKER_FILE, completed_row, store_result
from oed.study.tasks import Task, execute_task, expand, failed_outcome, validate_tasks


@dataclass
class StudyResult:
    rows: list[dict]  # in task order; of finished tasks only when interrupted
    output: Path
    files: list[Path]  # the table files and the plot
    interrupted: bool = False
    reused: int = 0  # tasks skipped by resume

    @property
    def failed(self) -> int:
        return sum(r["status"] == "failed" for r in self.rows)


def _earlier_results(out: Path) -> str:
    """What of an earlier study the folder holds ("" if nothing)."""
    complete = len(list(out.glob(f"*/{MARKER_FILE}")))
    if complete:
        return f"{complete} complete task(s)"
    return ", ".join(name for name in (MANIFEST, "study.json") if (out / name).exists())


def _other_command(manifest: dict, out: Path) -> str:
    """The command (not `oed study`) whose results the folder holds, e.g. "`oed run` (run 3f2a... of fig2a.toml)";
    "" if none."""
    command = manifest.get("command")
    word = command[1] if isinstance(command, list) and len(command) > 1 and isinstance(command[1], str) else ""
    kept = [n for n in RESULT_NAMES if n not in (MANIFEST, "checkpoint") and (out / n).exists()] + \
        (["checkpoint"] if (out / "checkpoint").is_dir() else [])
    if word == "study" or (not kept and word in ("", "study")):
        return ""
    name = f"`oed {word}`" if word else "another command"
    return f"{name} (run {manifest.get('run_id', '?')} of {manifest.get('case', '?')})" if manifest else ", ".join(kept)


def run_study(study: Study, output: str | Path | None = None, client=None, scheduler: str | None = None,
              workers: int | None = None, resume: bool = False, overwrite: bool = False, progress: bool = True,
              stream=None, tasks: list[Task] | None = None, command: list[str] | None = None) -> StudyResult:
    """Expand and validate the study, run its tasks on Dask, and write the results and the table.

    `client`: an existing `distributed.Client` (else one is made: `scheduler`
    or a local cluster of `workers`). A failed task is reported in one line and
    the others go on; Ctrl-C keeps the finished ones and returns with
    `interrupted` set.
    """
    if resume and overwrite:
        raise InputError("--overwrite", "replaces the results that --resume keeps; give one of them")
    tasks = expand(study) if tasks is None else tasks
    validate_tasks(tasks)
    out = Path(output) if output is not None else Path("results") / study.name
    folder = _study_folder(study, out, overwrite, command)
    stream = stream if stream is not None else sys.stderr
    with folder:  # locked from here on
        _check_earlier(folder, out, resume, overwrite)
        folder.claim()
        work = folder.dir  # with --overwrite: beside the earlier study's files, swapped for them at the end
        rows = _complete_rows(out, tasks, folder) if resume else {}
        reused = len(rows)
        pending = [t for t in tasks if t.id not in rows]
        if progress and reused:
            print(f"oed study {study.name}: {reused} of {len(tasks)} tasks complete already (--resume)", file=stream)
        interrupted = False
        if pending:
            bar = ProgressBar(len(pending), stream, f"oed study {study.name}") if progress else None
            interrupted = _run_pending(client, scheduler, workers, pending, work, rows, folder, bar)
        ordered, files = _write_outputs(study, tasks, rows, folder, interrupted)
        if overwrite:
            _remove_emptied(out)
    return StudyResult(rows=ordered, output=out, files=[folder.final(f) for f in files], interrupted=interrupted,
                       reused=reused)


def _study_folder(study: Study, out: Path, overwrite: bool, command: list[str] | None) -> RunFolder:
    """The run folder of the study, with the study file's bytes for the manifest's hash."""
    try:
        study_text = study.path.read_bytes()
    except OSError as exc:
        raise InputError(str(study.path), f"cannot read the study file ({exc.strerror})") from None
    return RunFolder(out, case_path=str(study.path), case_text=study_text,
                     command=command or ["oed", "study", str(study.path)], overwrite=overwrite,
                     resume=not overwrite, claim_on_write=True, stage=True)


def _check_earlier(folder: RunFolder, out: Path, resume: bool, overwrite: bool) -> None:
    """Refuse a folder that holds another command's results, or an earlier study's without --resume/--overwrite."""
    other = _other_command(folder.read_manifest(), out)
    if other and not overwrite:
        raise InputError("--output", f"{out} holds the results of {other}, not of a study; give another folder "
                         f"(--overwrite replaces them)")
    earlier = _earlier_results(out)
    if earlier and not (resume or overwrite):
        raise InputError("--output", f"{out} holds the results of an earlier study ({earlier}); give --resume "
                         f"to keep what is complete and run the rest, --overwrite to run every task again, "
                         f"or another folder")


def _complete_rows(out: Path, tasks: list[Task], folder: RunFolder) -> dict[str, dict]:
    """--resume: the rows of the tasks complete in the folder already (their files kept)."""
    rows: dict[str, dict] = {}
    for task in tasks:
        if (complete := completed_row(out, task)) is not None:
            rows[task.id] = complete[0]
            folder.wrote(*complete[1])
    return rows


def _run_pending(client, scheduler, workers, pending: list[Task], work: Path, rows: dict, folder: RunFolder,
                 bar) -> bool:
    """Run the pending tasks on `client` (or a cluster of its own), their rows into `rows`; True if interrupted."""
    try:
        if client is not None:
            _run_tasks(client, pending, work, rows, folder, bar)
        else:
            with dask_client(workers=workers, scheduler=scheduler) as own:
                _run_tasks(own, pending, work, rows, folder, bar)
    except KeyboardInterrupt:
        for task in pending:  # Ctrl-C may land between a task's marker and its row
            if task.id not in rows and (complete := completed_row(work, task)) is not None:
                rows[task.id] = {k: v for k, v in complete[0].items() if k != "reused"}
                folder.wrote(*complete[1])
        return True
    return False


def _write_outputs(study: Study, tasks: list[Task], rows: dict, folder: RunFolder, interrupted: bool):
    """The table, the command's report and the study's plot; the folder finished. (rows in task order, files)"""
    work = folder.dir
    written = [rows[t.id] for t in tasks if t.id in rows]  # their files where they are now ...
    ordered = [{**row, "results": str(folder.final(row["results"]))} for row in written]  # ... and will be
    files = write_table(study, ordered, work)
    report = COMMANDS[study.command].report
    if report is not None and ordered and not interrupted:
        files.extend(report(study, written, work))
    if study.plot and not interrupted:
        picture = plot_study(study, ordered, work / study.plot)
        if picture is not None:
            files.append(picture)
    folder.wrote(*files)
    failed = sum(r["status"] == "failed" for r in ordered)
    folder.finish("interrupted" if interrupted else "done",
                  note=f"{failed} of {len(ordered)} tasks failed" if failed else "")
    return ordered, files


def _remove_emptied(out: Path) -> None:
    """--overwrite: the earlier study's task folders that this one does not have are empty now."""
    for old in out.iterdir():
        if old.is_dir() and not old.is_symlink() and not any(old.iterdir()):
            old.rmdir()


def _run_tasks(client, tasks: list[Task], out: Path, rows: dict, folder: RunFolder, bar) -> None:
    from distributed import as_completed  # deferred: Dask takes about a second to import

    futures = {client.submit(execute_task, task, key=f"oed-{task.id}-{uuid.uuid4().hex[:8]}", pure=False): task
               for task in tasks}
    done = failed = 0
    threads, asked, waiting = 0, -math.inf, False
    remaining = len(futures)
    finished = as_completed(futures)
    try:
        while remaining:
            if time.monotonic() - asked > 1.0:  # workers may come and go on a shared cluster
                threads, asked = sum(client.nthreads().values()), time.monotonic()
                if threads == 0 and not waiting and bar:
                    bar.message("no Dask workers yet: the tasks wait for workers to join the scheduler")
                waiting = threads == 0
            if bar:
                bar.update(done=done, failed=failed, running=min(remaining, threads))
            batch = finished.next_batch(block=False)
            if not batch:
                time.sleep(0.1)
                if bar:
                    bar.tick()
                continue
            for future in batch:
                task = futures[future]
                try:
                    outcome = future.result()
                except Exception as exc:  # the worker died (KilledWorker) or could not run it
                    outcome = failed_outcome(task, f"{type(exc).__name__}: {exc}")
                future.release()
                row, written = store_result(out, task, outcome)
                folder.wrote(*written)
                rows[task.id] = row
                remaining -= 1
                if row["status"] == "failed":
                    failed += 1
                    if bar:
                        bar.message(f"task {task.id} failed: {row['error']}")
                else:
                    done += 1
        if bar:
            bar.update(done=done, failed=failed, running=0)
    except BaseException:
        client.cancel([f for f in futures if not f.done()])
        raise
    finally:
        if bar:
            bar.close()
