"""Runs that survive interruption, full disks, a second run, huge sizes and hostile input.

Interruption: what CasADi does with a pending Python signal, on an Ipopt
solve in this process; the whole `oed run` flow in this process (the signals
sent from inside a start); and, marked slow, real `oed run` subprocesses
signalled once the first start's file exists, with a second run tried into
the same folder meanwhile. Write failures: on a 12 KiB tmpfs where mounting
is permitted, under a 12 KiB file size limit for every user, into a read-only
tmpfs (root) or a folder without write permission (other users), and, always,
by making the low-level write fail like a full disk at every write of a run
in turn. Then run folders
(manifest, refusal, --overwrite, lock), the memory estimate of a solve
against the measured peak of a fresh process, the planners' size bounds, and
the smaller kinds of hostile input.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import re
import resource
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from oed.cli import main
from oed.errors import OutputError
from oed.io import storage
from oed.io.interrupt import StopRequest, deferred, stop_requests

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MPLBACKEND="Agg")

# A run with three starts that takes well under a second in this process (coarse grid, tiny NLP).
TINY = """\
title = "tiny"
[model]
name = "diffusion2d"
[grid]
nx = 8
nt = 8
[[sensors]]
static = [0.3, 0.5]
[design.planner]
nfe = 4
starts = STARTS
degree = 6
rank = 3
"""

# Starts of about a second each, nearly all of it inside Ipopt (double integrators kept 0.3 apart, tight
# tolerance); setup takes about 4 s.
SLOW = """\
title = "slow starts"
[model]
name = "diffusion2d"
[grid]
nx = 30
nt = 60
[[sensors]]
static = [0.1, 0.1]
[[sensors]]
static = [0.1, 0.5]
[[sensors]]
static = [0.1, 0.9]
[design]
min_distance = 0.3
[design.vehicle]
name = "double_integrator"
max_speed = 0.7
max_acceleration = 2.0
[design.planner]
starts = 8
tol = 1e-9
"""


def tiny_case(tmp_path: Path, starts: int = 3, name: str = "tiny.toml") -> Path:
    path = tmp_path / name
    path.write_text(TINY.replace("STARTS", str(starts)))
    return path


def one_error_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("oed: "), lines[0]
    return lines[0]


def temporary_files(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if p.name.endswith(storage.TEMPORARY_SUFFIX)]


def check_files_complete(folder: Path) -> None:
    """Every file a run left is whole: JSON parses strictly, npz loads, PNG has its header and end."""
    for p in folder.rglob("*"):
        if p.suffix == ".json":
            json.loads(p.read_text(), parse_constant=lambda token: pytest.fail(f"{p}: {token} in JSON"))
        elif p.suffix == ".npz":
            with np.load(p) as data:
                assert data.files
        elif p.suffix == ".png":
            data = p.read_bytes()
            assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[-8:-4] == b"IEND", p
    assert temporary_files(folder) == []


# -- atomic writes: injected failures ---------------------------------------------

def full_disk_after(monkeypatch, writes: int, once: bool = False) -> list:
    """Make every low-level write after the first `writes` (with `once`: only the next) fail like a full
    disk, half written."""
    real = storage._write_data
    calls = []

    def write(f, data):
        calls.append(os.readlink(f"/proc/self/fd/{f.fileno()}"))  # the temporary file's name
        if len(calls) > writes and not (once and len(calls) > writes + 1):
            f.write(data[: len(data) // 2])
            f.flush()
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(f, data)

    monkeypatch.setattr(storage, "_write_data", write)
    return calls


def test_a_failed_write_keeps_the_earlier_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "design.json"
    storage.write_json(target, {"run": 1})
    before = target.read_bytes()
    full_disk_after(monkeypatch, 0)
    with pytest.raises(OutputError) as failure:
        storage.write_json(target, {"run": 2, "data": list(range(1000))})
    assert str(target) in str(failure.value) and "No space left on device" in str(failure.value)
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["design.json"]


def test_a_group_write_changes_no_file_when_one_fails(tmp_path, monkeypatch):
    a, b = tmp_path / "design.json", tmp_path / "design.npz"
    storage.write_group({a: b"old json", b: b"old npz"})
    full_disk_after(monkeypatch, 1)  # the first new file is staged, the second fails
    with pytest.raises(OutputError) as failure:
        storage.write_group({a: b"new json", b: b"new npz"})
    assert str(b) in str(failure.value)
    assert a.read_bytes() == b"old json" and b.read_bytes() == b"old npz"
    assert temporary_files(tmp_path) == []


def test_an_interrupted_write_leaves_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "manifest.json"
    storage.write_json(target, {"status": "running"})

    def interrupted(f, data):
        f.write(data[:3])
        raise KeyboardInterrupt

    monkeypatch.setattr(storage, "_write_data", interrupted)
    with pytest.raises(KeyboardInterrupt):
        storage.write_json(target, {"status": "done"})
    assert json.loads(target.read_text()) == {"status": "running"}
    assert temporary_files(tmp_path) == []


def test_result_files_get_the_usual_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        storage._UMASK = None
        path = storage.write_text(tmp_path / "x.json", "{}")
    finally:
        os.umask(old)
        storage._UMASK = None
    assert path.stat().st_mode & 0o777 == 0o644  # as open() gives, not mkstemp's 0o600


def test_strict_json_writes_non_finite_values_as_null_with_a_note():
    text = storage.dumps({"fim": np.array([[1.0, np.nan], [np.inf, 2.0]]), "ok": 1.5}, note=True)
    data = json.loads(text, parse_constant=lambda token: pytest.fail(f"{token} in JSON"))
    assert data["fim"] == [[1.0, None], [None, 2.0]] and data["ok"] == 1.5
    assert data["non_finite"]["values"] == ["fim[0][1] = nan", "fim[1][0] = inf"]
    assert "non_finite" not in json.loads(storage.dumps({"fim": [[1.0]]}, note=True))


def count_writes_of_a_run(tmp_path, monkeypatch, case) -> int:
    calls = full_disk_after(monkeypatch, 10**9)
    assert main(["run", "--no-search", str(case), "-q", "-o", str(tmp_path / "counted")]) == 0
    monkeypatch.undo()
    return len(calls)


@pytest.mark.parametrize("once", [False, True], ids=["disk-full-from-then-on", "one-write-fails"])
def test_a_run_that_cannot_write_names_the_path_and_leaves_whole_files(tmp_path, monkeypatch, capsys, once):
    case = tiny_case(tmp_path, starts=2)
    # the run folder's writes only: the NLP cache's entry (written once per structure, a failure only logged)
    # would make the count depend on which tests ran before
    case.write_text(case.read_text().replace("[design.planner]\n", "[design.planner]\ncache = false\n"))
    writes = count_writes_of_a_run(tmp_path, monkeypatch, case)
    # manifest, 2 x (start json + npz), design json + npz, design.png, final manifest
    assert writes == 9
    capsys.readouterr()
    for k in range(writes):  # the write that fails is each one in turn
        out = tmp_path / f"full{k}"
        calls = full_disk_after(monkeypatch, k, once)
        code = main(["run", "--no-search", str(case), "-q", "-o", str(out)])
        monkeypatch.undo()
        captured = capsys.readouterr()
        assert code == 1, (k, captured.err)
        line = one_error_line(captured.err)
        failed = Path(calls[k]).name  # the temporary file of the write that failed
        assert line.startswith(f"oed: error: {out}") and "No space left on device" in line, line
        assert Path(line.split(": ")[2]).name in failed, (line, failed)
        check_files_complete(out)
        assert (out / "design.json").exists() == (out / "design.npz").exists()  # written together or not at all
        assert not (out / ".oed.lock").exists()
        manifest = json.loads((out / "manifest.json").read_text()) if (out / "manifest.json").exists() else None
        if k == 0:
            assert manifest is None  # the run never claimed the folder
            continue
        results = sorted(str(p.relative_to(out)) for p in out.rglob("*.*") if p.name != "manifest.json")
        if once:  # the manifest says what failed and lists what was written
            assert manifest["status"] == "failed" and "OutputError" in manifest["note"], manifest
            assert manifest["files"] == results
        else:  # nothing more could be written: the manifest still says running (and no lock is held)
            assert manifest["status"] == "running" and manifest["files"] == []


# -- atomic writes: a real full disk and a read-only folder -------------------------

class FullDisk:
    """A folder in which writing a file beyond 12 KiB fails with `reason`, while `filling()` is active."""

    def __init__(self, folder: Path, reason: str, file_size_limit: bool):
        self.folder, self.reason, self._limit = folder, reason, file_size_limit

    @contextlib.contextmanager
    def filling(self):
        if not self._limit:  # a real 12 KiB file system is full by itself
            yield
            return
        # RLIMIT_FSIZE: a write past 12 KiB fails with EFBIG (SIGXFSZ ignored, as a full disk fails with ENOSPC)
        soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
        handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (12 * 1024, hard))
        try:
            yield
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
            signal.signal(signal.SIGXFSZ, handler)


def _mount_tmpfs(mount_point: Path) -> str | None:
    """Mount a 12 KiB tmpfs (needs root); None, or why it cannot be mounted here."""
    mount_point.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=12k", "tmpfs", str(mount_point)],
                          capture_output=True, text=True)
    return None if done.returncode == 0 else (done.stderr.strip() or str(done.returncode))


@pytest.fixture(params=["tmpfs", "file size limit"])
def full_disk(request, tmp_path):
    """A 12 KiB tmpfs where mounting is permitted (root), and, for every user, a file size limit on this
    process: each write failure is a real one of the operating system, so at least one variant runs anywhere."""
    folder = tmp_path / "disk"
    if request.param == "file size limit":
        folder.mkdir()
        yield FullDisk(folder, "File too large", True)
        return
    why = _mount_tmpfs(folder)
    if why is not None:
        pytest.skip(f"cannot mount a tmpfs here ({why}); the file size limit variant covers a full disk")
    try:
        yield FullDisk(folder, "No space left on device", False)
    finally:
        subprocess.run(["umount", "-l", str(folder)], check=False)


@pytest.fixture(params=["read-only tmpfs", "no write permission"])
def read_only_folder(request, tmp_path):
    """An empty folder no file can be written into, and the operating system's words for it: a tmpfs remounted
    read-only where mounting is permitted (root), a folder without write permission for other users (root
    writes regardless of permissions)."""
    if request.param == "no write permission":
        if os.geteuid() == 0:
            pytest.skip("root writes regardless of permissions; the read-only tmpfs variant covers root")
        folder = tmp_path / "out"
        folder.mkdir()
        folder.chmod(0o555)
        try:
            yield folder, "Permission denied"
        finally:
            folder.chmod(0o755)
        return
    disk = tmp_path / "disk"
    why = _mount_tmpfs(disk)
    if why is not None:
        pytest.skip(f"cannot mount a tmpfs here ({why}); the permission variant covers other users")
    try:
        (disk / "out").mkdir()
        done = subprocess.run(["mount", "-o", "remount,ro", str(disk)], capture_output=True, text=True)
        assert done.returncode == 0, f"a tmpfs mounted here could not be remounted read-only: {done.stderr}"
        yield disk / "out", "Read-only file system"
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def test_a_full_disk_keeps_the_earlier_file(full_disk):
    target = full_disk.folder / "design.json"
    storage.write_json(target, {"small": True})
    before = target.read_bytes()
    with pytest.raises(OutputError) as failure, full_disk.filling():
        storage.write_bytes(target, os.urandom(64 * 1024))
    assert str(target) in str(failure.value) and full_disk.reason in str(failure.value)
    assert target.read_bytes() == before
    assert sorted(p.name for p in full_disk.folder.iterdir()) == ["design.json"]


def test_oed_run_on_a_full_disk_gives_one_line_and_whole_files(full_disk, tmp_path, capsys):
    case = tiny_case(tmp_path, starts=2)
    out = full_disk.folder / "out"
    with full_disk.filling():
        code = main(["run", "--no-search", str(case), "-q", "-o", str(out)])
    assert code == 1
    line = one_error_line(capsys.readouterr().err)
    assert line.startswith(f"oed: error: {out}/") and full_disk.reason in line, line
    check_files_complete(out)
    assert not (out / ".oed.lock").exists()


def test_oed_run_and_plot_into_a_read_only_folder(read_only_folder, tmp_path, capsys):
    out, reason = read_only_folder
    case = tiny_case(tmp_path)
    assert main(["run", "--no-search", str(case), "-q", "-o", str(out)]) == 1
    line = one_error_line(capsys.readouterr().err)
    assert line.startswith(f"oed: error: {out}/") and reason in line, line
    assert main(["plot", str(case), "-o", str(out / "x.png")]) == 1
    line = one_error_line(capsys.readouterr().err)
    assert line.startswith(f"oed: error: {out / 'x.png'}: cannot write ({reason}"), line
    assert list(out.iterdir()) == []


# -- one run, one folder -----------------------------------------------------------

def test_a_folder_with_another_runs_results_is_refused(tmp_path, capsys):
    case = tiny_case(tmp_path)
    out = tmp_path / "out"
    assert main(["run", "--no-search", str(case), "-q", "-o", str(out)]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    capsys.readouterr()
    assert main(["run", "--no-search", str(case), "-q", "-o", str(out)]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line.startswith(f"oed: error: --output: {out} holds the results of an earlier run (run "
                           f"{manifest['run_id']} of {case}, done)"), line
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_manifest_and_start_files_say_which_run_and_case(tmp_path, capsys):
    case = tiny_case(tmp_path)
    out = tmp_path / "out"
    argv = ["run", "--no-search", str(case), "-q", "-o", str(out)]
    assert main(argv) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    sha = hashlib.sha256(case.read_bytes()).hexdigest()
    from oed import __version__

    assert manifest["command"] == ["oed", *argv] and manifest["oed_version"] == __version__
    assert manifest["case"] == str(case) and manifest["case_sha256"] == sha and manifest["status"] == "done"
    assert manifest["started"] <= manifest["finished"]
    on_disk = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file() and p.name != "manifest.json")
    assert manifest["files"] == on_disk
    stamp = {"run_id": manifest["run_id"], "case": str(case), "case_sha256": sha}
    for k in range(3):
        assert json.loads((out / "starts" / f"start{k}.json").read_text())["info"]["run"] == stamp
    assert json.loads((out / "design.json").read_text())["info"]["run"] == stamp
    assert not (out / ".oed.lock").exists()


def test_overwrite_clears_the_earlier_run_and_only_its_files(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", "--no-search", str(tiny_case(tmp_path, starts=3)), "-q", "-o", str(out)]) == 0
    first = json.loads((out / "manifest.json").read_text())["run_id"]
    (out / "my notes.txt").write_text("mine")
    (out / ".design.json.x1y2.tmp").write_text("left by a killed write")
    assert main(["run", "--no-search", str(tiny_case(tmp_path, starts=1, name="one.toml")), "-q", "-o", str(out),
                 "--overwrite"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["run_id"] != first
    assert sorted(p.name for p in (out / "starts").iterdir()) == ["start0.json", "start0.npz"]
    assert (out / "my notes.txt").read_text() == "mine"
    assert temporary_files(out) == []
    assert json.loads((out / "design.json").read_text())["info"]["run"]["run_id"] == manifest["run_id"]


def test_a_run_that_fails_before_writing_leaves_the_folder_as_it_was(tmp_path, capsys, monkeypatch):
    from oed_diffusion.model import Diffusion2D

    out = tmp_path / "out"
    assert main(["run", "--no-search", str(tiny_case(tmp_path)), "-q", "-o", str(out)]) == 0
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    solves = []
    real = Diffusion2D.solve
    monkeypatch.setattr(Diffusion2D, "solve", lambda self, *a, **k: solves.append(1) or real(self, *a, **k))
    bad = tmp_path / "static_fixed.toml"  # static_convex chooses the locations: fixed starts are refused
    bad.write_text(TINY.split("[design.planner]")[0] + '[design]\ninitial_positions = "fixed"\n'
                                                      '[design.planner]\nname = "static_convex"\n')
    capsys.readouterr()
    for target in (out, tmp_path / "new" / "folder"):
        assert main(["run", "--no-search", str(bad), "-q", "-o", str(target), "--overwrite"]) == 2
        line = one_error_line(capsys.readouterr().err)
        assert line.startswith("oed: error: design.initial_positions: static_convex chooses"), line
    assert solves == []  # refused before any PDE solve
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before  # earlier results intact
    assert not (tmp_path / "new").exists()  # the folders it made are gone again


def test_a_folder_locked_by_a_running_run_is_refused(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    with open(out / ".oed.lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # what a running `oed run` holds
        assert main(["run", "--no-search", str(tiny_case(tmp_path)), "-q", "-o", str(out), "--overwrite"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line == f"oed: error: --output: {out} is being written by another run right now; wait for it or " \
                   f"choose another folder"
    assert sorted(p.name for p in out.iterdir()) == [".oed.lock"]


def test_a_killed_run_is_named_and_overwrite_replaces_it(tmp_path, capsys):
    out = tmp_path / "out"
    (out / "starts").mkdir(parents=True)
    storage.write_json(out / "manifest.json", {"run_id": "abc", "case": "x.toml", "status": "running",
                                               "files": ["starts/start0.json"]})
    storage.write_json(out / "starts" / "start0.json", {})
    case = tiny_case(tmp_path, starts=1)
    assert main(["run", "--no-search", str(case), "-q", "-o", str(out)]) == 2
    assert "(run abc of x.toml, running when it ended: it was killed)" in one_error_line(capsys.readouterr().err)
    assert main(["run", "--no-search", str(case), "-q", "-o", str(out), "--overwrite"]) == 0
    assert json.loads((out / "manifest.json").read_text())["status"] == "done"


# -- interruption: what CasADi does with a pending Python signal --------------------

def _ipopt(n: int = 40_000):
    """A smooth convex NLP that Ipopt solves in about 20 iterations and half a second."""
    import casadi as ca

    x = ca.SX.sym("x", n)
    f = ca.sum1((x - 1) ** 4) + ca.sum1((x[1:] - x[:-1]) ** 2)
    solver = ca.nlpsol("S", "ipopt", {"x": x, "f": f}, {"ipopt.print_level": 0, "ipopt.sb": "yes",
                                                         "print_time": False, "error_on_fail": False})
    return solver, [5.0] * n


def _signal_during(solver, x0, delays, stop: StopRequest):
    """Solve with SIGINTs sent from another thread: the k-th `delays[k]` seconds after the handler ran for the
    one before (the first: after the start). Chained so that two signals never wait together, which would merge
    them into one (a process has one pending SIGINT): on a loaded machine CasADi checks for signals rarely."""
    seen = []
    handled = threading.Semaphore(0)
    real = stop.handle

    def handle(signum, frame):
        seen.append(time.perf_counter())
        handled.release()
        real(signum, frame)

    def send():
        for k, delay in enumerate(delays):
            if k and not handled.acquire(timeout=30):
                return
            time.sleep(delay)
            os.kill(os.getpid(), signal.SIGINT)

    signal.signal(signal.SIGINT, handle)
    sender = threading.Thread(target=send)
    start = time.perf_counter()
    sender.start()
    solver(x0=x0)
    end = time.perf_counter()
    sender.join()
    return solver.stats(), seen, start, end


def test_the_first_signal_does_not_abort_ipopt_inside_casadi():
    solver, x0 = _ipopt()
    with stop_requests() as stop:
        stats, seen, start, end = _signal_during(solver, x0, [0.1], stop)
        assert stop() is True
    assert len(seen) == 1 and start < seen[0] < end  # CasADi ran the handler in the middle of the solve ...
    assert stats["return_status"] == "Solve_Succeeded" and stats["iter_count"] > 5  # ... and went on


def test_the_second_signal_stops_at_once_even_where_casadi_swallows_it():
    solver, x0 = _ipopt()
    with stop_requests() as stop:
        stats, seen, start, end = _signal_during(solver, x0, [0.05, 0.05], stop)
        assert len(seen) == 2 and start < seen[0] < seen[1] < end, (start, seen, end)
        # The solve ended right after the second signal: within three of its iterations (timed in this very solve,
        # so the bound holds on a loaded machine too) ...
        per_iteration = (end - start) / max(stats["iter_count"], 1)
        assert end - seen[1] < 3 * per_iteration + 0.05, (end - seen[1], per_iteration)
        # ... but CasADi catches the KeyboardInterrupt raised in its signal check and returns a status instead ...
        assert stats["return_status"] == "NonIpopt_Exception_Thrown"
        assert stop.forced
        with pytest.raises(KeyboardInterrupt):  # ... so the next stop() raises it again
            stop()


def test_signals_are_held_back_while_deferred():
    with stop_requests() as stop:
        with deferred():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
            assert not stop.requested
        time.sleep(0.05)
        assert stop.requested


# -- interruption: the run, in this process ------------------------------------------

def _signal_in_start(monkeypatch, start: int, signals: int) -> None:
    """Send SIGINT to this process `signals` times as the planner begins start number `start`."""
    from oed_pyomo.planner import PyomoDaePlanner

    real, calls = PyomoDaePlanner.make_step, []

    def make_step(self, *args, **kw):
        calls.append(1)
        if len(calls) == start + 1:
            for _ in range(signals):
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.01)  # the handler runs here
        return real(self, *args, **kw)

    monkeypatch.setattr(PyomoDaePlanner, "make_step", make_step)


def test_ctrl_c_in_a_start_lets_it_finish_and_keeps_the_result(tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    _signal_in_start(monkeypatch, start=1, signals=1)
    assert main(["run", "--no-search", str(tiny_case(tmp_path, starts=3)), "-o", str(out)]) == 130
    captured = capsys.readouterr()
    assert "SIGINT: stopping after the current solver call" in captured.err
    assert "interrupted: the best of 2 finished start(s) is kept" in captured.out
    design = json.loads((out / "design.json").read_text())
    assert design["interrupted"] is True and [s["start"] for s in design["starts"]] == [0, 1]
    assert design["starts"] == _finished_starts(out)
    assert json.loads((out / "manifest.json").read_text())["status"] == "interrupted"
    check_files_complete(out)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handlers restored


def test_ctrl_c_twice_stops_at_once(tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    _signal_in_start(monkeypatch, start=1, signals=2)
    assert main(["run", "--no-search", str(tiny_case(tmp_path, starts=3)), "-o", str(out)]) == 130
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line == f"oed: interrupted: stopped at once; the 1 finished start(s) are in {out / 'starts'}; " \
                   f"no design.json was written"
    assert not (out / "design.json").exists() and len(_finished_starts(out)) == 1
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "interrupted" and manifest["note"].startswith("KeyboardInterrupt")
    check_files_complete(out)
    assert not (out / ".oed.lock").exists()


def test_ctrl_c_before_any_start_leaves_the_folder_untouched(tmp_path, monkeypatch, capsys):
    from oed_pyomo.planner import PyomoDaePlanner

    out = tmp_path / "out"
    real_setup = PyomoDaePlanner.setup

    def setup(self, problem):
        os.kill(os.getpid(), signal.SIGINT)  # during the setup: no start begins
        return real_setup(self, problem)

    monkeypatch.setattr(PyomoDaePlanner, "setup", setup)
    assert main(["run", "--no-search", str(tiny_case(tmp_path)), "-q", "-o", str(out)]) == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == "oed: interrupted before any start finished"
    assert not out.exists()


# -- interruption: real `oed run` processes -----------------------------------------

def _start_run(case: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "oed.cli", "run", "--no-search", str(case), "-o", str(out)], cwd=ROOT,
                            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(path: Path, process: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if process.poll() is not None:
            pytest.fail(f"the run ended ({process.returncode}) before {path} appeared:\n{process.stderr.read()}")
        if time.monotonic() > deadline:
            process.kill()
            pytest.fail(f"{path} did not appear within {timeout} s")
        time.sleep(0.02)


def _finished_starts(out: Path) -> list[dict]:
    names = sorted((out / "starts").glob("start*.json"), key=lambda p: int(p.stem[5:]))
    return [json.loads(p.read_text())["starts"][0] for p in names]


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_one_signal_stops_the_run_after_the_current_start(tmp_path, signum):
    case = tmp_path / "slow.toml"
    case.write_text(SLOW)
    out = tmp_path / "out"
    run = _start_run(case, out)
    _wait_for(out / "starts" / "start0.json", run)
    if signum == signal.SIGINT:  # meanwhile a second run into the same folder is refused at once
        second = subprocess.run([sys.executable, "-m", "oed.cli", "run", "--no-search", str(case), "-o", str(out), "--overwrite"],
                                cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)
        assert second.returncode == 2 and "is being written by another run right now" in one_error_line(second.stderr)
        assert run.poll() is None, "the first run ended before the second was tried"
    time.sleep(0.3)  # into the next start's Ipopt solve
    run.send_signal(signum)
    stdout, stderr = run.communicate(timeout=120)
    assert run.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert "KeyboardInterruptException" not in stderr  # no word from CasADi: Ipopt was not aborted
    assert f"{signal.Signals(signum).name}: stopping after the current solver call" in stderr
    design = json.loads((out / "design.json").read_text())
    starts = _finished_starts(out)
    assert design["interrupted"] is True
    assert 2 <= len(starts) < 8  # the start running at the signal finished and counts; no later one began
    assert design["starts"] == starts
    assert all(s["status"] == "Solve_Succeeded" and s["iterations"] > 0 for s in starts)
    assert design["criteria_hifi"]["D"] == pytest.approx(min(s["criterion_hifi"] for s in starts), rel=1e-12)
    assert f"interrupted: the best of {len(starts)} finished start(s) is kept" in stdout
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "interrupted" and "design.json" in manifest["files"]
    check_files_complete(out)
    assert not (out / ".oed.lock").exists()


@pytest.mark.slow
def test_a_second_signal_stops_at_once_and_keeps_the_finished_starts(tmp_path):
    case = tmp_path / "slow.toml"
    case.write_text(SLOW)
    out = tmp_path / "out"
    run = _start_run(case, out)
    _wait_for(out / "starts" / "start0.json", run)
    time.sleep(0.2)
    run.send_signal(signal.SIGINT)
    # two SIGINTs the run has not yet seen are one to Python (a signal's handler runs once however often it was
    # raised meanwhile): the second is sent once the run has said it saw the first, so it lands in the same solve
    # on an idle machine as on a loaded one
    seen = []
    for line in run.stderr:
        seen.append(line)
        if "SIGINT: stopping after the current solver call" in line:
            break
    run.send_signal(signal.SIGINT)
    finished_then = len(list((out / "starts").glob("start*.json")))  # the starts done at the second signal
    stdout, rest = run.communicate(timeout=120)
    stderr = "".join(seen) + rest
    assert run.returncode == 130 and "Traceback" not in stderr
    starts = _finished_starts(out)
    # at once: the start running at the second signal is cut (one more may have ended as the signal arrived),
    # and none of the remaining of the case's 8 starts is begun
    assert len(starts) <= finished_then + 1 and len(starts) < 8, (finished_then, len(starts))
    assert len(starts) >= 1 and all(s["status"] == "Solve_Succeeded" for s in starts)  # the cut start is not kept
    assert stderr.strip().splitlines()[-1] == (f"oed: interrupted: stopped at once; the {len(starts)} finished "
                                               f"start(s) are in {out / 'starts'}; no design.json was written")
    assert not (out / "design.json").exists()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "interrupted"
    assert manifest["files"] == sorted(f"starts/start{k}.{e}" for k in range(len(starts)) for e in ("json", "npz"))
    check_files_complete(out)
    assert not (out / ".oed.lock").exists()


# -- sizes: the memory of a solve, and the planners' bounds --------------------------

PEAK = """
import sys
from oed_diffusion.model import Diffusion2D

def status(key):  # VmRSS: resident now; VmHWM: its peak (of this process image: a fork's parent is not counted)
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith(key))

model = Diffusion2D(nx=int(sys.argv[1]), nt=int(sys.argv[2]))
before = status("VmRSS")
model.solve()
print(status("VmHWM") - before, model.memory_estimate().bytes)
"""


@pytest.mark.parametrize("nx, nt", [(60, 120), (120, 40), (40, 480), (300, 4)])
def test_the_memory_estimate_of_a_solve_is_within_15_percent_of_its_peak(nx, nt):
    """Measured: the growth of the peak resident memory of a fresh process over one solve.

    The estimate, 8 (m+1)(nt+1)((nx+2)^2 + (nx+2)(nx+4) + (nx+4)^2) + 1700 nx^2 bytes, was within 6% of
    it here (the default grid: 52.2 MB estimated, 53.9 MB measured, 15.0 kB per interior node), from
    fields-dominated grids to LU-dominated ones (nt = 4); 15% leaves room for other allocators.
    """
    done = subprocess.run([sys.executable, "-c", PEAK, str(nx), str(nt)], capture_output=True, text=True, env=ENV,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    measured, estimate = (int(v) for v in done.stdout.split())
    assert measured > 30e6  # large enough to be measured above the allocator's noise
    assert estimate == pytest.approx(measured, rel=0.15), (measured, estimate)


def _sized_case(tmp_path, grid: str, where: str = "grid") -> Path:
    path = tmp_path / "sized.toml"
    table = grid if where == "model" else f"[grid]\n{grid}"
    path.write_text(f'[model]\nname = "diffusion2d"\n{table}\n[[sensors]]\nstatic = [0.5, 0.5]\n')
    return path


def solve_bytes(nx: int, nt: int, m: int = 3) -> int:
    """The stated peak of one solve (docs, and the measured test above): three arrays of 8 (m+1)(nt+1) bytes per
    (nx+2)^2, (nx+2)(nx+4) and (nx+4)^2 nodes, and 1700 bytes per interior node for the operators and the LU."""
    return 8 * (m + 1) * (nt + 1) * ((nx + 2) ** 2 + (nx + 2) * (nx + 4) + (nx + 4) ** 2) + 1700 * nx * nx


def stated_size(line: str) -> float:
    """The bytes of "needs about 1.06 TiB" in an error line."""
    number, unit = re.search(r"needs about ([0-9.]+) (B|KiB|MiB|GiB|TiB)", line).groups()
    return float(number) * 1024 ** ["B", "KiB", "MiB", "GiB", "TiB"].index(unit)


@pytest.mark.parametrize("grid, where, fields, nx, nt", [
    ("nx = 100000", "grid", "grid.nx, grid.nt", 100000, 120),  # nt: the default 120
    ("nx = 3000", "model", "model.nx, grid.nt", 3000, 120),
    ("nx = 8\nnt = 100000000", "grid", "grid.nx, grid.nt", 8, 100000000),
])
def test_a_grid_too_large_for_the_memory_is_refused_before_allocating(tmp_path, capsys, monkeypatch, grid, where,
                                                                      fields, nx, nt):
    import tracemalloc

    monkeypatch.setenv("OED_MEMORY_LIMIT", "8GiB")
    case = _sized_case(tmp_path, grid, where)
    tracemalloc.start()
    try:
        for command in (["evaluate", str(case)], ["plot", str(case), "-o", str(tmp_path / "x.png")],
                        ["run", "--no-search", str(case), "-o", str(tmp_path / "out")]):
            assert main(command) == 2
            line = one_error_line(capsys.readouterr().err)
            assert line.startswith(f"oed: error: {fields}: one solve with nx = {nx}, nt = {nt} needs about "), line
            assert stated_size(line) == pytest.approx(solve_bytes(nx, nt), rel=5e-3)  # 3 significant digits
            assert "more than the memory limit of 8 GiB (OED_MEMORY_LIMIT=8GiB)" in line, line
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50e6  # nothing of the grid's size was allocated
    assert not (tmp_path / "x.png").exists() and not (tmp_path / "out").exists()


def test_the_memory_limit_defaults_to_half_the_machine_and_can_be_set(tmp_path, capsys, monkeypatch):
    from oed.core.validate import machine_memory, memory_limit

    monkeypatch.delenv("OED_MEMORY_LIMIT", raising=False)
    limit, source = memory_limit()
    with open("/proc/meminfo") as f:
        total = int(f.readline().split()[1]) * 1024  # MemTotal, an independent reading
    assert machine_memory() <= total * 1.01 and limit == pytest.approx(machine_memory() / 2, rel=1e-9)
    assert "0.5 of this machine's" in source
    case = _sized_case(tmp_path, "nx = 60\nnt = 120")
    assert 49 * 2 ** 20 < solve_bytes(60, 120) < 50 * 2 ** 20  # 49.8 MiB: between the two limits below
    monkeypatch.setenv("OED_MEMORY_LIMIT", "49MiB")
    assert main(["evaluate", str(case)]) == 2
    assert stated_size(one_error_line(capsys.readouterr().err)) == pytest.approx(solve_bytes(60, 120), rel=5e-3)
    monkeypatch.setenv("OED_MEMORY_LIMIT", "50MiB")
    assert main(["evaluate", str(case)]) == 0
    capsys.readouterr()
    monkeypatch.setenv("OED_MEMORY_LIMIT", "plenty")
    assert main(["evaluate", str(case)]) == 2
    assert one_error_line(capsys.readouterr().err).startswith("oed: error: OED_MEMORY_LIMIT: must be a memory size")


def test_a_model_built_in_python_checks_its_memory_before_solving(monkeypatch):
    from oed.errors import InputError
    from oed_diffusion.model import Diffusion2D

    monkeypatch.setenv("OED_MEMORY_LIMIT", "1GiB")
    model = Diffusion2D(nx=1000)
    with pytest.raises(InputError, match=r"^model\.nx, model\.nt: one solve with nx = 1000, nt = 120 needs about"):
        model.solve()


PLANNER_SIZES = {
    # option = value: the field named, the allowed range in the message
    "nfe = 10000000": ("design.planner.nfe", "must be an integer in [1, 500], got 10000000"),
    "starts = 100000000": ("design.planner.starts", "must be an integer in [1, 1000], got 100000000"),
    "ncp = 50": ("design.planner.ncp", "must be an integer in [1, 10], got 50"),
    "degree = 1000": ("design.planner.degree", "must be an integer in [0, 64], got 1000"),
    "max_iter = 10000000000": ("design.planner.max_iter", "must be an integer in [1, 100000], got 10000000000"),
    "nfe = 400\nncp = 5": ("design.planner.nfe", "nfe x ncp = 400 x 5 collocation points, more than 1000"),
    'name = "static_convex"\ncandidates = 100000': ("design.planner.candidates",
                                                    "must be an integer in [2, 201] (points per axis"),
}


@pytest.mark.parametrize("options", sorted(PLANNER_SIZES), ids=lambda o: o.replace("\n", " "))
def test_planner_sizes_are_bounded_before_any_solve(tmp_path, capsys, options):
    field, message = PLANNER_SIZES[options]
    case = tmp_path / "case.toml"
    case.write_text(TINY.split("[design.planner]")[0] + f"[design]\ninitial_positions = \"free\"\n"
                    f"[design.planner]\n{options}\n")
    for command in (["evaluate", str(case)], ["run", "--no-search", str(case), "-o", str(tmp_path / "out")]):
        assert main(command) == 2
        line = one_error_line(capsys.readouterr().err)
        assert line.startswith(f"oed: error: {field}: {message}"), line
    assert not (tmp_path / "out").exists()


# -- hostile input: one line naming the field, exit 2 -------------------------------

SMALL = """\
title = "small"
[model]
name = "diffusion2d"
[grid]
nx = 12
nt = 12
[[sensors]]
name = "s1"
static = [0.5, 0.5]
sigma = SIGMA
"""


@pytest.mark.parametrize("sigma", ["1e300", "1e-300", "1e13", "1e-13"])
def test_a_sigma_outside_double_precision_is_refused(tmp_path, capsys, sigma):
    case = tmp_path / "sigma.toml"
    case.write_text(SMALL.replace("SIGMA", sigma))
    assert main(["evaluate", str(case), "--json"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line == (f"oed: error: sensors[0].sigma: must lie in [1e-12, 1e+12] (the FIM scales with 1/sigma^2: "
                    f"beyond, it leaves double precision), got {float(sigma):g}")


def test_the_criteria_at_the_ends_of_the_sigma_range_scale_exactly(tmp_path, capsys):
    """M(sigma) = M(1) / sigma^2, so D = D(1) + m ln sigma^2, A = sigma^2 A(1), E = E(1) / sigma^2, Turing
    unchanged: at sigma = 1e-12 and 1e12 every criterion still holds these relations to 1e-9."""
    def criteria(sigma):
        case = tmp_path / "sigma.toml"
        case.write_text(SMALL.replace("SIGMA", sigma))
        assert main(["evaluate", str(case), "--json"]) == 0
        return json.loads(capsys.readouterr().out)["criteria"]

    one = criteria("1.0")
    m = 3
    for sigma in (1e-12, 1e12):
        got = criteria(repr(sigma))
        assert got["D"] == pytest.approx(one["D"] + m * np.log(sigma**2), rel=1e-9)
        assert got["A"] == pytest.approx(one["A"] * sigma**2, rel=1e-9)
        assert got["E"] == pytest.approx(one["E"] / sigma**2, rel=1e-9)
        assert got["turing"] == pytest.approx(one["turing"], rel=1e-9)


def _strict(text: str):
    return json.loads(text, parse_constant=lambda token: pytest.fail(f"{token} in JSON output"))


def test_a_singular_fim_is_marked_in_strict_json(tmp_path, capsys):
    case = tmp_path / "edge.toml"  # a sensor on the boundary, where y = g = 0: it learns nothing
    case.write_text(SMALL.replace("SIGMA", "1.0").replace("static = [0.5, 0.5]", "static = [0.0, 0.5]"))
    assert main(["evaluate", str(case), "--json"]) == 0
    out = capsys.readouterr().out
    assert len(out.splitlines()) == 1
    data = _strict(out)
    assert data["fim"] == [[0.0] * 3] * 3 and data["fim_rank"] == 0 and data["singular"] is True
    assert data["criteria"]["D"] is None and data["criteria"]["A"] is None
    assert data["note"].startswith("criteria A, D, turing are null: the FIM (rank 0 of 3) is singular")
    assert main(["evaluate", str(case)]) == 0
    assert "FIM rank 0 of 3: singular" in capsys.readouterr().out


def test_a_fim_that_is_not_finite_is_an_error(tmp_path, capsys, monkeypatch):
    import oed.core.evaluation

    monkeypatch.setattr(oed.core.evaluation, "fisher_information", lambda *a, **k: np.full((3, 3), np.nan))
    case = tmp_path / "case.toml"
    case.write_text(SMALL.replace("SIGMA", "1.0"))
    assert main(["evaluate", str(case), "--json"]) == 1
    captured = capsys.readouterr()
    assert captured.out == ""
    assert one_error_line(captured.err).startswith("oed: error: the FIM has non-finite entries")


def test_run_json_is_strict(tmp_path, capsys):
    assert main(["run", "--no-search", str(tiny_case(tmp_path, starts=1)), "-q", "--json", "-o", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert len(out.splitlines()) == 1
    data = _strict(out)
    assert data["optimal"] is True and data["interrupted"] is False and "non_finite" not in data


def test_plot_output_names(tmp_path, capsys):
    case = tmp_path / "case.toml"
    case.write_text(SMALL.replace("SIGMA", "1.0"))
    assert main(["plot", str(case), "-o", str(tmp_path / "x.txt")]) == 2
    assert one_error_line(capsys.readouterr().err) == (f"oed: error: --output: {tmp_path / 'x.txt'}: a figure is "
                                                       f"written as .png, .pdf, .svg, not .txt")
    assert not (tmp_path / "x.txt").exists()
    assert main(["plot", str(case), "-o", str(tmp_path / "noext")]) == 0
    assert capsys.readouterr().out.strip() == f"wrote {tmp_path / 'noext.png'}"
    assert (tmp_path / "noext.png").read_bytes()[:4] == b"\x89PNG" and not (tmp_path / "noext").exists()
    for suffix, magic in (("pdf", b"%PDF"), ("svg", b"<?xml")):
        assert main(["plot", str(case), "-o", str(tmp_path / f"x.{suffix}")]) == 0
        assert (tmp_path / f"x.{suffix}").read_bytes()[:len(magic)] == magic
    capsys.readouterr()


@pytest.mark.parametrize("nesting", ["array", "inline-table"])
def test_deeply_nested_toml_is_one_line(tmp_path, capsys, nesting):
    depth = 20000
    value = "[" * depth + "]" * depth if nesting == "array" else "{a = " * depth + "1" + "}" * depth
    case = tmp_path / "deep.toml"
    case.write_text(f"title = {value}\n")
    assert main(["evaluate", str(case)]) == 2
    assert one_error_line(capsys.readouterr().err) == f"oed: error: {case}: malformed TOML: nested too deeply to read"


def test_terminal_control_characters_are_never_printed(tmp_path, capsys):
    evil = "\\u001b[2J\\u001b]0;owned\\u0007"
    case = tmp_path / "evil.toml"
    case.write_text(TINY.replace("STARTS", "2").replace('title = "tiny"', f'title = "{evil}"')
                    .replace("static = [0.3, 0.5]", f'static = [0.3, 0.5]\nname = "{evil}"'))
    outputs = []
    assert main(["evaluate", str(case)]) == 0
    outputs.append(capsys.readouterr())
    assert main(["run", "--no-search", str(case), "-o", str(tmp_path / "out")]) == 0
    outputs.append(capsys.readouterr())
    (tmp_path / "key.toml").write_text(f'"{evil}" = 1\n')
    assert main(["evaluate", str(tmp_path / "key.toml")]) == 2
    outputs.append(capsys.readouterr())
    text = "".join(o.out + o.err for o in outputs)
    assert "\x1b" not in text and "\x07" not in text
    assert "\\x1b[2J\\x1b]0;owned\\x07" in outputs[0].out  # shown, escaped
    assert outputs[1].out.startswith("case: \\x1b[2J")
    assert outputs[2].err.startswith("oed: error: \\x1b[2J")


def test_a_point_outside_the_domain_is_called_so(tmp_path, capsys):
    case = tmp_path / "case.toml"
    case.write_text(SMALL.replace("SIGMA", "1.0").replace("static = [0.5, 0.5]", "static = [1.5, 0.5]"))
    assert main(["evaluate", str(case)]) == 2
    assert one_error_line(capsys.readouterr().err) == ("oed: error: sensors[0].static: point [1.5, 0.5] lies "
                                                       "outside the domain [0.0, 0.0]..[1.0, 1.0]")


def test_a_sampled_path_holds_its_end_points_outside_its_times(tmp_path):
    import oed

    case = oed.parse_case(SMALL.replace("SIGMA", "1.0").replace(
        "static = [0.5, 0.5]", "times = [0.25, 0.5]\npoints = [[0.2, 0.3], [0.6, 0.7]]"))
    path = case.sensors[0].path
    np.testing.assert_array_equal(path.position([0.0, 0.1, 0.25, 0.5, 0.9, 1.0]),
                                  [[0.2, 0.3], [0.2, 0.3], [0.2, 0.3], [0.6, 0.7], [0.6, 0.7], [0.6, 0.7]])


def test_json_is_written_only_through_the_strict_writer():
    """`json.dump(s)` writes NaN as an invalid token by default: every JSON oed prints or saves goes through
    `oed.io.storage.dumps` (a guard for commands added later, e.g. `oed online`, `oed study`)."""
    offenders = [f"{p.relative_to(ROOT)}:{n}" for folder in ("oed", "plugins") for p in (ROOT / folder).rglob("*.py")
                 if p.name != "storage.py" for n, line in enumerate(p.read_text().splitlines(), 1)
                 if "json.dump" in line]
    assert offenders == []


# -- hostile input, second round: damaged checkpoints, closed pipes, unbounded sizes, silent errors -------------

# An online experiment of two segments that takes a few seconds (coarse grids, a small NLP).
ONLINE = """\
title = "online, two segments"
[model]
name = "diffusion2d"
theta = [0.1, 0.6, 0.8]
[grid]
nx = 8
nt = 10
[[sensors]]
static = [0.1, 0.1]
sigma = 1e-3
[[sensors]]
static = [0.1, 0.9]
sigma = 1e-3
[design.planner]
nfe = 4
ncp = 1
[online]
theta_true = [0.15, 0.5, 0.7]
replan_every = 0.5
sample_every = 0.1
[online.simulator]
grid = {nx = 11, nt = 20}
"""


def online_case(tmp_path: Path, text: str = ONLINE, **replacements) -> Path:
    for old, new in replacements.items():
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    path = tmp_path / "online.toml"
    path.write_text(text)
    return path


def refuse_any_solve(monkeypatch):
    """Make a PDE solve fail the test: what is checked 'before any solve' must not get there."""
    from oed_diffusion.model import Diffusion2D

    def solve(*args, **kwargs):
        raise AssertionError("a PDE was solved before the input was refused")

    monkeypatch.setattr(Diffusion2D, "solve", solve)


def a_checkpoint(folder: Path) -> Path:
    """A well-formed checkpoint file (its state is not a real run's: these tests damage it before it is read)."""
    from oed.closedloop.online_run import CHECKPOINT, FORMAT

    meta = {"format": FORMAT, "case_text": ONLINE, "case_name": "online", "case_path": "online.toml", "seed": 0}
    return storage.write_npz(folder / CHECKPOINT, _state=np.array(storage.dumps({"meta": meta, "state": {}})),
                             data_times=np.linspace(0.0, 1.0, 200))


@pytest.mark.parametrize("damage", ["truncated", "bytes-changed", "empty", "not-a-zip", "no-meta", "meta-types"])
def test_a_damaged_checkpoint_is_refused_naming_the_file(tmp_path, capsys, damage):
    path = a_checkpoint(tmp_path)
    data = bytearray(path.read_bytes())
    if damage == "truncated":
        data = data[: len(data) // 2]
    elif damage == "bytes-changed":  # inside the stored array: only the CRC-32 notices
        middle = len(data) // 2
        data[middle:middle + 4] = bytes(b ^ 0xFF for b in data[middle:middle + 4])
    elif damage == "empty":
        data = b""
    elif damage == "not-a-zip":
        data = b"\x93NUMPY" + b"\x00" * 100
    elif damage == "no-meta":
        storage.write_npz(path, _state=np.array(storage.dumps(["a list, not a document"])))
        data = path.read_bytes()
    else:
        storage.write_npz(path, _state=np.array(storage.dumps({"meta": {"format": 1, "seed": "0"}, "state": {}})))
        data = path.read_bytes()
    path.write_bytes(bytes(data))
    assert main(["online", "--resume", str(tmp_path)]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line.startswith("oed: error: --resume: ") and str(path) in line, line


def test_resume_of_a_finished_run_says_so_and_changes_nothing(tmp_path, capsys, monkeypatch):
    """A finished run: `oed online` prints each segment line once; --resume then neither rebuilds nor rewrites."""
    import oed.closedloop.online_run

    out = tmp_path / "out"
    assert main(["online", str(online_case(tmp_path)), "-o", str(out), "--no-plot"]) == 0
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    segments = [line for line in lines if line.startswith("t = ")]
    assert [line.split(":")[0] for line in segments] == ["t = 0.5", "t = 1"], captured.out
    assert "t = 0.5:" not in captured.err  # the segment lines go to stdout alone
    manifest = (out / "manifest.json").read_bytes()
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*")}

    def no_rebuild(*args, **kwargs):
        raise AssertionError("a finished run was rebuilt")

    monkeypatch.setattr(oed.closedloop.online_run, "build_experiment", no_rebuild)
    assert main(["online", "--resume", str(out)]) == 0
    captured = capsys.readouterr()
    assert "complete" in captured.err and "nothing resumed" in captured.out
    assert [line for line in captured.out.splitlines() if line.startswith("t = ")] == segments
    assert (out / "manifest.json").read_bytes() == manifest
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == stamps


def _closed_pipe(argv: list[str]) -> subprocess.CompletedProcess:
    """Run `oed ARGV` with its stdout a pipe whose reader has gone (what `| head -1` leaves once head exits)."""
    read, write = os.pipe()
    os.close(read)
    try:
        return subprocess.run([sys.executable, "-m", "oed.cli", *argv], stdout=write, stderr=subprocess.PIPE,
                              text=True, cwd=ROOT, env=ENV, timeout=300)
    finally:
        os.close(write)


@pytest.mark.parametrize("command", ["evaluate-json", "study-check"])
def test_a_closed_pipe_ends_quietly(tmp_path, command):
    case = tiny_case(tmp_path)
    study = tmp_path / "study.toml"
    study.write_text(f'base = "{case.name}"\ncommand = "evaluate"\n[sweep]\n"sensors[0].sigma" = [1.0, 2.0]\n')
    done = _closed_pipe(["evaluate", str(case), "--json"] if command == "evaluate-json"
                        else ["study", str(study), "--check"])
    assert done.returncode == 1, done.stderr
    assert "Traceback" not in done.stderr and "BrokenPipe" not in done.stderr, done.stderr


@pytest.mark.parametrize("key, value, allowed", [
    ("replan_every", "1e-9", "[0.001, 1]"), ("replan_every", "1e-5", "[0.001, 1]"),
    ("sample_every", "1e-9", "[1e-05, 1]"), ("sample_every", "2.0", "[1e-05, 1]")])
def test_online_segments_and_samples_are_bounded_before_any_solve(tmp_path, capsys, monkeypatch, key, value, allowed):
    refuse_any_solve(monkeypatch)
    old = {"replan_every": "replan_every = 0.5", "sample_every": "sample_every = 0.1"}[key]
    case = online_case(tmp_path, **{old: f"{key} = {value}"})
    assert main(["online", str(case), "-o", str(tmp_path / "out")]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line.startswith(f"oed: error: online.{key}: must lie in {allowed}") and f"got {float(value):g}" in line
    assert not (tmp_path / "out").exists()


def test_too_many_replan_times_are_refused(tmp_path, capsys, monkeypatch):
    refuse_any_solve(monkeypatch)
    times = ", ".join(f"{k / 2000:g}" for k in range(1, 2000))
    case = online_case(tmp_path, **{"replan_every = 0.5": f"replan_times = [{times}]"})
    assert main(["online", str(case)]) == 2
    assert "online.replan_times: may hold at most 999 times" in one_error_line(capsys.readouterr().err)


def test_the_simulators_memory_is_checked_before_any_solve(tmp_path, capsys, monkeypatch):
    refuse_any_solve(monkeypatch)
    case = online_case(tmp_path, **{"grid = {nx = 11, nt = 20}": "grid = {nx = 100000}"})
    assert main(["online", str(case), "-o", str(tmp_path / "out")]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line.startswith("oed: error: online.simulator.grid.nx") and "memory limit" in line, line


def test_internal_arguments_are_not_offered_as_options(tmp_path, capsys, monkeypatch):
    refuse_any_solve(monkeypatch)
    for table in ("simulator", "estimator"):
        case = online_case(tmp_path, text=ONLINE + f"[online.{table}]\nbogus = 1\n" if table == "estimator" else
                           ONLINE + "bogus = 1\n")
        assert main(["online", str(case)]) == 2
        line = one_error_line(capsys.readouterr().err)
        assert f"online.{table}.bogus: unknown option" in line, line
        allowed = line.split("allowed: ")[1].split(", ")
        assert allowed and not {"theta0", "horizon", "seed", "sample_every", "actuators", "theta_true"} & set(allowed)


@pytest.mark.parametrize("kind", ["fifo", "device"])
def test_a_case_file_that_would_block_or_read_forever_is_refused_at_once(tmp_path, kind):
    """A FIFO would block and /dev/zero read until memory runs out: in a subprocess's time limit, each is
    refused by `oed run` before any folder is made."""
    path = tmp_path / "case.toml" if kind == "fifo" else Path("/dev/zero")
    if kind == "fifo":
        os.mkfifo(path)
    done = subprocess.run([sys.executable, "-m", "oed.cli", "run", "--no-search", str(path), "-o", str(tmp_path / "out")],
                          capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=120)
    assert done.returncode == 2, done.stderr
    line = one_error_line(done.stderr)
    assert line == f"oed: error: {path}: cannot read the case file: it is not a regular file (a pipe, socket or " \
                   f"device)", line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("kind", ["folder", "too-large"])
def test_a_folder_or_a_huge_file_as_the_case_is_refused(tmp_path, capsys, kind):
    if kind == "folder":
        path = tmp_path
    else:
        path = tmp_path / "case.toml"
        path.write_text("title = 'large'\n" + "# padding\n" * 120_000)
    for argv in (["evaluate", str(path)], ["run", "--no-search", str(path), "-o", str(tmp_path / "out")],
                 ["study", str(path), "--check"]):
        assert main(argv) == 2
        line = one_error_line(capsys.readouterr().err)
        assert line.startswith(f"oed: error: {path}: ") and ("a folder" in line or "1 MiB" in line), line
        assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("field, text", [("title", 'title = "{long}"\n'),
                                         ("sensors[0].name", '[[sensors]]\nname = "{long}"\nstatic = [0.5, 0.5]\n')])
def test_text_fields_are_bounded(tmp_path, capsys, field, text):
    case = tmp_path / "case.toml"
    long = "x" * 200_000
    case.write_text(text.format(long=long) + '[model]\nname = "diffusion2d"\n[grid]\nnx = 6\nnt = 6\n'
                    + ('[[sensors]]\nstatic = [0.3, 0.3]\n' if field == "title" else ""))
    for argv in (["evaluate", str(case)], ["plot", str(case), "-o", str(tmp_path / "p.png")]):
        assert main(argv) == 2
        line = one_error_line(capsys.readouterr().err)
        assert line == f"oed: error: {field}: must be at most {1000 if field == 'title' else 100} characters, got 200000"
    assert not (tmp_path / "p.png").exists()


def test_a_time_step_far_beyond_the_stated_accuracy_is_refused(tmp_path, capsys):
    """tf = 1e6 with nt = 40 gave FIM[0,0] 1.52e6 against 2.24e5 at nt = 4000; dt <= 0.25 is accepted."""
    case = tmp_path / "case.toml"
    base = '[model]\nname = "diffusion2d"\n[grid]\nnx = 6\nnt = {nt}\n[horizon]\ntf = {tf}\n[[sensors]]\nstatic = [0.3, 0.3]\n'
    case.write_text(base.format(nt=40, tf=1e6))
    assert main(["evaluate", str(case)]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line.startswith("oed: error: horizon.tf, grid.nt: the time step tf / nt = 1e+06 / 40 = 2.5e+04 is beyond "
                           "0.25") and "nt >= 4000000" in line, line
    case.write_text(base.format(nt=40, tf=10.0))  # dt = 0.25: at the bound
    assert main(["evaluate", str(case), "--json"]) == 0
    capsys.readouterr()


def test_the_time_step_bound_is_where_the_fim_error_grows_past_a_few_percent():
    """The bound's reason, measured: Crank-Nicolson's error in the FIM against nt = 2560, second order in dt."""
    from oed.core.fim import fisher_information
    from oed.core.fleet import Sensor
    from oed.core.geometry import Path as SensorPath, Window
    from oed_diffusion.model import MAX_TIME_STEP, Diffusion2D

    sensors = [Sensor(SensorPath.static(p), 1.0) for p in ([0.3, 0.4], [0.7, 0.6], [0.5, 0.2])]
    theta = np.array([0.1, 0.6, 0.8])

    def fim(nt):
        solution = Diffusion2D(nx=12, nt=nt).solve(theta, 1.0)
        return fisher_information(solution, sensors, Window(0.0, 1.0))

    reference = fim(2560)
    errors = {dt: np.max(np.abs(fim(round(1 / dt)) - reference)) / np.max(np.abs(reference))
              for dt in (MAX_TIME_STEP / 2, MAX_TIME_STEP, 2 * MAX_TIME_STEP)}
    assert errors[MAX_TIME_STEP] < 0.05 < 0.2 < errors[2 * MAX_TIME_STEP]
    assert errors[MAX_TIME_STEP] / errors[MAX_TIME_STEP / 2] == pytest.approx(4, rel=0.25)  # second order


def test_unknown_keys_are_errors_even_beside_their_valid_twin(tmp_path, capsys):
    case = tmp_path / "case.toml"
    case.write_text('[model]\nname = "diffusion2d"\ntheta = [0.1, 0.6, 0.8]\nnominal = [0.1, 0.6, 0.8]\n'
                    '[grid]\nnx = 6\nnt = 6\n[[sensors]]\nstatic = [0.3, 0.3]\n')
    assert main(["evaluate", str(case)]) == 2
    assert "model.nominal: is the default of model.theta" in one_error_line(capsys.readouterr().err)


def test_plot_into_a_path_under_a_file_says_so(tmp_path, capsys):
    (tmp_path / "FILE").write_text("")
    case = tiny_case(tmp_path)
    assert main(["plot", str(case), "-o", str(tmp_path / "FILE" / "x.png")]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line == f"oed: error: --output: cannot write {tmp_path / 'FILE' / 'x.png'}: {tmp_path / 'FILE'} is a " \
                   f"file, not a folder"


def test_plot_without_output_says_where_it_wrote(tmp_path, capsys, monkeypatch):
    case = tiny_case(tmp_path)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    assert main(["plot", str(case)]) == 0
    out = capsys.readouterr().out
    assert out.strip() == f"wrote {work / 'oed-plot.png'} (no -o given: the current folder)"
    assert (work / "oed-plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_messages_show_numbers_as_numbers(tmp_path, capsys):
    from oed.errors import InputError

    assert str(InputError("x", f"got {[np.float64(0.5), np.int64(3)]}")) == "x: got [0.5, 3]"
    case = tiny_case(tmp_path)
    case.write_text(case.read_text() + "[design]\nwindow = [0.5, 0.25]\n")
    assert main(["run", "--no-search", str(case), "-o", str(tmp_path / "out")]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "got [0.5, 0.25]" in line and "np." not in line, line


def test_a_malformed_study_file_is_named_once(tmp_path, capsys):
    study = tmp_path / "bad_study.toml"
    study.write_text("base = [\n")
    assert main(["study", str(study), "--check"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line.count(str(study)) == 1 and "malformed TOML" in line, line


def test_a_busy_folder_is_refused_before_the_case_is_even_read(tmp_path, capsys, monkeypatch):
    """The lock is taken first: a second `oed run` into a busy folder does none of its own setup."""
    import oed.api

    out = tmp_path / "out"
    out.mkdir()
    holder = os.open(out / ".oed.lock", os.O_CREAT | os.O_RDWR)
    fcntl.flock(holder, fcntl.LOCK_EX | fcntl.LOCK_NB)

    def no_setup(*args, **kwargs):
        raise AssertionError("the case was loaded before the folder's lock was taken")

    monkeypatch.setattr(oed.api, "load_case", no_setup)
    try:
        assert main(["run", "--no-search", str(tiny_case(tmp_path)), "-o", str(out)]) == 2
    finally:
        os.close(holder)
    assert "is being written by another run right now" in one_error_line(capsys.readouterr().err)


def test_sigma_has_one_rule_everywhere():
    """Case files, sensors, vehicles, samples and the simulator refuse the same sigmas with the same message."""
    from oed.errors import InputError
    from oed.core.fleet import Sensor
    from oed.core.geometry import Path as SensorPath
    from oed.closedloop.measurements import Measurements
    from oed.core.problem import Vehicle
    from oed.core.validate import sigma

    static = SensorPath.static([0.5, 0.5])
    for bad in (0.0, -1.0, 1e13, 1e-13, float("nan"), float("inf")):
        with pytest.raises(InputError) as rule:
            sigma(bad, "x")
        checks = [lambda: Sensor(static, bad, "x"), lambda: Vehicle("sensor", "x", static, None, True, bad, None, None, 0),
                  lambda: Measurements([0.1], [0], [[0.5, 0.5]], [1.0], [bad])]
        for check in checks:
            with pytest.raises(InputError) as err:
                check()
            assert err.value.message == rule.value.message, (bad, err.value)


def test_a_planners_availability_is_asked_once():
    """api.build_planner asks (naming the case's table); the optimizer and an online experiment reuse its word."""
    from oed.design.planner import Planner

    class Counting(Planner):
        asked = 0

        def unavailable_reason(self):
            Counting.asked += 1
            return None

        def setup(self, problem):
            pass

        def make_step(self, *args, **kwargs):
            raise NotImplementedError

    planner = Counting()
    for where in ("design.planner.solver", "design.planner", "design.planner"):
        planner.require_available(where)
    assert Counting.asked == 1

    class Missing(Counting):
        def unavailable_reason(self):
            return "'ipopt' cannot run here: not on PATH"

    from oed.errors import InputError

    with pytest.raises(InputError) as err:
        Missing().require_available("design.transcription.solver")
    assert str(err.value) == "design.transcription.solver: 'ipopt' cannot run here: not on PATH"
