"""Output folders, full disks, signals and studies under hostile conditions (the third hostile round).

Each test makes the situation itself (an empty -o, a symbolic link that leads nowhere, a study base that is a
FIFO, a full disk in the middle of --overwrite, a signal at a known point of a run) and checks what is left:
the one line said, the exit status, and which files exist and what they hold.
"""

from __future__ import annotations

import errno
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from oed.cli import main
from oed.design import search
from oed.io import storage
from oed.study import montecarlo

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MPLBACKEND="Agg")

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
starts = 2
degree = 6
rank = 3
"""


def tiny_case(tmp_path: Path, name: str = "tiny.toml", text: str = TINY) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def one_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = [line for line in err.strip().splitlines() if not line.startswith("[oed]")]
    assert len(lines) == 1, err
    assert lines[0].startswith("oed: "), lines[0]
    return lines[0]


# -- output folders -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("command", ["run", "plot", "online", "study"])
def test_an_empty_output_is_refused_naming_the_option(tmp_path, monkeypatch, capsys, command):
    monkeypatch.chdir(tmp_path)
    assert main([command, str(tiny_case(tmp_path)), "-o", ""]) == 2
    assert one_line(capsys.readouterr().err).startswith("oed: error: --output: is empty")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny.toml"]  # no results/, no oed-plot.png


def test_a_symbolic_link_loop_as_output_is_named_as_one(tmp_path, capsys):
    (tmp_path / "a").symlink_to(tmp_path / "b")
    (tmp_path / "b").symlink_to(tmp_path / "a")
    for out in (tmp_path / "a", tmp_path / "a" / "inner"):
        assert main(["run", str(tiny_case(tmp_path)), "-o", str(out)]) == 2
        assert one_line(capsys.readouterr().err) == (f"oed: error: --output: {tmp_path / 'a'} is a symbolic link "
                                                     f"loop; give a folder for the results")


def test_a_dangling_symbolic_link_as_output_says_where_it_points(tmp_path, capsys):
    (tmp_path / "link").symlink_to(tmp_path / "gone" / "x")
    assert main(["run", str(tiny_case(tmp_path)), "-o", str(tmp_path / "link")]) == 2
    assert one_line(capsys.readouterr().err) == (f"oed: error: --output: {tmp_path / 'link'} is a symbolic link to "
                                                 f"{tmp_path / 'gone' / 'x'}, which does not exist; give a folder "
                                                 f"for the results")
    assert not (tmp_path / "gone").exists()


# -- studies --------------------------------------------------------------------------------------------------

def study_file(tmp_path: Path, base: str) -> Path:
    path = tmp_path / "study.toml"
    path.write_text(f'base = "{base}"\ncommand = "evaluate"\n[sweep]\n"grid.nx" = [8, 9]\n')
    return path


def test_a_study_resumed_into_an_oed_run_folder_leaves_its_manifest(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", "--no-search", "-q", str(tiny_case(tmp_path)), "-o", str(out)]) == 0
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    capsys.readouterr()
    study = study_file(tmp_path, "tiny.toml")
    assert main(["study", str(study), "--resume", "-o", str(out)]) == 2
    line = one_line(capsys.readouterr().err)
    assert line.startswith(f"oed: error: --output: {out} holds the results of `oed run` (run ")
    assert "not of a study" in line
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


@pytest.mark.parametrize("kind", ["fifo", "dev-zero", "3.3 MB"])
def test_a_study_base_is_read_as_a_case_file_is(tmp_path, capsys, kind):
    if kind == "fifo":
        os.mkfifo(tmp_path / "base.toml")  # opened for reading, this would block until a writer comes
        base, said = "base.toml", "it is not a regular file (a pipe, socket or device)"
    elif kind == "dev-zero":
        base, said = "/dev/zero", "it is not a regular file (a pipe, socket or device)"
    else:
        (tmp_path / "base.toml").write_text(TINY + "#" * 3_300_000 + "\n")
        base, said = "base.toml", "more than the limit of 1048576 (1 MiB)"
    assert main(["study", str(study_file(tmp_path, base)), "--check"]) == 2
    line = one_line(capsys.readouterr().err)
    assert line.startswith("oed: error: base: ") and said in line, line


def test_montecarlo_as_a_command_prints_its_usage_and_points_to_oed_study(tmp_path, capsys):
    assert montecarlo.main(["--help"]) == 0
    shown = capsys.readouterr().out
    assert shown.startswith("usage: python -m oed.study.montecarlo STUDY_FOLDER") and "oed study STUDY.toml" in shown
    assert montecarlo.main([]) == 2
    assert "oed study STUDY.toml" in capsys.readouterr().err
    assert montecarlo.main([str(tmp_path)]) == 2
    assert one_line(capsys.readouterr().err).startswith(f"oed: error: {tmp_path / 'study.json'}: cannot read")


def test_montecarlo_runs_as_a_module_without_a_warning():
    done = subprocess.run([sys.executable, "-W", "error", "-m", "oed.study.montecarlo", "--help"], cwd=ROOT,
                          env=ENV, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stderr == "", done.stderr


# -- --overwrite on a full disk -------------------------------------------------------------------------------

def files_of(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


class Calls(list):
    """The temporary files written, and (`real`) the write that was replaced."""


def disk_full_after(monkeypatch, writes: int) -> list:
    """Every low-level write after the first `writes` fails like a full disk, half written (None: none fails)."""
    real = storage._write_data
    calls = Calls()

    def write(f, data):
        calls.append(os.readlink(f"/proc/self/fd/{f.fileno()}"))
        if writes is not None and len(calls) > writes:
            f.write(data[: len(data) // 2])
            f.flush()
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(f, data)

    monkeypatch.setattr(storage, "_write_data", write)
    calls.real = real
    return calls


@pytest.fixture(scope="module")
def earlier_run(tmp_path_factory):
    """A finished run (two starts, design, figure, manifest) and the number of files an overwrite writes."""
    where = tmp_path_factory.mktemp("earlier")
    case = tiny_case(where)
    assert main(["run", "--no-search", "-q", "--json", str(case), "-o", str(where / "out")]) == 0
    return case, where / "out"


def test_an_overwrite_that_succeeds_replaces_every_earlier_file_and_leaves_no_staging(earlier_run, tmp_path,
                                                                                        monkeypatch, capsys):
    case, earlier = earlier_run
    out = tmp_path / "out"
    shutil.copytree(earlier, out)
    (out / "notes.txt").write_text("mine")  # not oed's: stays
    old = json.loads((out / "manifest.json").read_text())
    calls = disk_full_after(monkeypatch, None)
    capsys.readouterr()
    assert main(["run", "--no-search", "-q", "--json", str(case), "-o", str(out), "--overwrite"]) == 0
    new = json.loads((out / "manifest.json").read_text())
    assert new["status"] == "done" and new["run_id"] != old["run_id"]
    assert sorted(files_of(out)) == sorted(new["files"] + ["manifest.json", "notes.txt"])
    assert all(json.loads((out / "starts" / f"start{k}.json").read_text())["info"]["run"]["run_id"] == new["run_id"]
               for k in range(2))
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []  # no staging folder, no lock
    summary = json.loads(capsys.readouterr().out)
    assert all(Path(v).parent in (out, out / "starts") for v in summary["files"].values()), summary["files"]
    assert len(calls) == 9  # the manifest twice, 2 starts x 2 files, design.json/npz, design.png


@pytest.mark.parametrize("writes", [0, 1, 5, 7, 8])
def test_an_overwrite_on_a_full_disk_keeps_the_earlier_results_whole(earlier_run, tmp_path, monkeypatch, capsys,
                                                                     writes):
    """The disk fills at the new run's first write (its manifest), at its first start's file, at design.json,
    at design.png or at its final manifest (writes 0, 1, 5, 7, 8 of the 9 counted above): the earlier files stay byte for byte, and the line says so."""
    case, earlier = earlier_run
    out = tmp_path / "out"
    shutil.copytree(earlier, out)
    before = files_of(out)
    disk_full_after(monkeypatch, writes)
    capsys.readouterr()
    assert main(["run", "--no-search", "-q", str(case), "-o", str(out), "--overwrite"]) == 1
    line = one_line(capsys.readouterr().err)
    assert line.startswith(f"oed: error: {out}/") and "No space left on device" in line, line
    assert line.endswith(f"the new results were not kept: the earlier run's results in {out} are unchanged")
    assert files_of(out) == before
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []


# -- signals --------------------------------------------------------------------------------------------------

SEARCHED = TINY + "[design.search]\nstarts = 12\nfollowed = 4\n"


def signal_at_local_optimization(monkeypatch, number: int, signals: int, signum=signal.SIGINT) -> list:
    """Send `signum` to this process `signals` times as the global phase's local optimization number `number`
    (counting from 1) ends, as if they came while it ran; returns what every finished one gave (Psi, times, knots)."""
    real, finished = search.local_optimum, []

    def local_optimum(model, space, knots, iterations, *args, **kw):
        value, z, success = real(model, space, knots, iterations, *args, **kw)
        finished.append((value, space.times, z))
        if len(finished) == number:
            for _ in range(signals):
                os.kill(os.getpid(), signum)
                time.sleep(0.01)  # the handler runs here
        return value, z, success

    monkeypatch.setattr(search, "local_optimum", local_optimum)
    return finished


def test_a_first_ctrl_c_in_the_global_phase_keeps_its_best_path_so_far(tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    finished = signal_at_local_optimization(monkeypatch, 6, 1)
    assert main(["run", str(tiny_case(tmp_path, text=SEARCHED)), "-o", str(out)]) == 130
    captured = capsys.readouterr()
    assert "SIGINT: stopping after the current solver call" in captured.err
    assert len(finished) == 6  # the optimization under way when the signal came finished; none began after it
    psi, times, knots = min(finished, key=lambda f: f[0])
    design = json.loads((out / "design.json").read_text())
    assert design["interrupted"] is True and design["optimal"] is False
    assert "interrupted after 6 local optimizations" in design["status"]
    assert f"cheap Psi {psi:.5g}" in design["starts"][0]["from"]
    with np.load(out / "design.npz") as arrays:
        assert np.allclose(arrays["times"], times) and np.allclose(arrays["positions"], knots, atol=1e-12)
    assert json.loads((out / "manifest.json").read_text())["status"] == "interrupted"
    assert "interrupted: the best of 1 finished start(s) is kept" in captured.out


def test_a_second_ctrl_c_in_the_global_phase_stops_at_once_with_a_final_line(tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    finished = signal_at_local_optimization(monkeypatch, 3, 2)
    assert main(["run", str(tiny_case(tmp_path, text=SEARCHED)), "-o", str(out)]) == 130
    assert len(finished) == 3  # the second signal came as the third ended: nothing more ran
    assert capsys.readouterr().err.strip().splitlines()[-1] == ("oed: interrupted: stopped at once; no start had "
                                                                "finished; no design.json was written")
    assert not out.exists()  # nothing had been written: the folder is left as it was (absent)


def test_sighup_stops_a_run_as_sigterm_does(tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    signal_at_local_optimization(monkeypatch, 4, 1, signal.SIGHUP)
    assert main(["run", str(tiny_case(tmp_path, text=SEARCHED)), "-o", str(out)]) == 130
    assert "SIGHUP: stopping after the current solver call" in capsys.readouterr().err
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "interrupted" and "design.json" in manifest["files"]
    assert not (out / ".oed.lock").exists()
    assert signal.getsignal(signal.SIGHUP) is signal.SIG_DFL  # handlers restored


HELPER = """
import os, signal, sys
from oed.plotting import FigureWriter
writer = FigureWriter()
print(writer.helper_pid, flush=True)
if sys.argv[1] == "kill":
    sys.stdin.readline()  # the test has read the pid
    os.kill(os.getpid(), signal.SIGKILL)
writer.close()  # at once, the helper still importing matplotlib
print("closed", flush=True)
"""


def gone(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] in ("Z", "X")  # ended, not yet reaped
    except FileNotFoundError:
        return True


def wait_gone(pid: int, limit: float = 60) -> bool:
    deadline = time.monotonic() + limit  # a generous bound; the helper sees its parent gone within a second
    while not gone(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    return gone(pid)


@pytest.mark.skipif(not sys.platform.startswith("linux") or (os.cpu_count() or 1) < 2,
                    reason="the helper runs only where a process can be forked safely (Linux, two cores or more)")
@pytest.mark.parametrize("how", ["close", "kill"])
def test_the_figure_helper_never_outlives_the_run(how):
    """Closed while it still imports matplotlib, it is ended at once; its parent killed by SIGKILL (no cleanup at
    all), it notices and exits by itself."""
    run = subprocess.Popen([sys.executable, "-c", HELPER, how], cwd=ROOT, env=ENV, stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pid = int(run.stdout.readline())
    if how == "kill":
        run.stdin.write("go\n")
        run.stdin.flush()
    out, err = run.communicate(timeout=120)
    if how == "close":
        assert run.returncode == 0 and out.strip() == "closed" and err == "", err
        assert gone(pid)  # close() returned after the helper ended
    else:
        assert run.returncode == -signal.SIGKILL
        assert wait_gone(pid), f"the helper {pid} lives on after its parent was killed"


STARTING = """
import os, signal, sys
sys.argv[0] = "oed"  # as the console script is named


class SignalOnNumpy:  # Ctrl-C as the command's own imports begin (numpy is the first of them)
    def find_spec(self, name, path=None, target=None):
        if name == "numpy":
            os.kill(os.getpid(), signal.SIGINT)
        return None


sys.meta_path.insert(0, SignalOnNumpy())
import oed.cli
print("not stopped")
"""


def test_a_ctrl_c_while_the_command_starts_ends_with_one_line():
    done = subprocess.run([sys.executable, "-c", STARTING], cwd=ROOT, env=ENV, capture_output=True, text=True,
                          timeout=120)
    assert (done.returncode, done.stdout, done.stderr) == (130, "", "oed: interrupted\n")


def test_importing_the_command_line_module_leaves_the_signal_handlers_alone():
    done = subprocess.run([sys.executable, "-c", "import signal, oed.cli; print(signal.getsignal(signal.SIGINT) is "
                           "signal.default_int_handler, signal.getsignal(signal.SIGTERM) is signal.SIG_DFL)"],
                          cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)
    assert done.stdout.split() == ["True", "True"], done.stderr


@pytest.fixture(scope="module")
def study_client():
    from oed.study import client

    with client(workers=1) as c:
        yield c


@pytest.mark.parametrize("writes", [0, 2, 9])
def test_a_study_overwrite_on_a_full_disk_keeps_the_earlier_study_whole(tmp_path, monkeypatch, study_client, writes):
    """The disk fills at the new study's 1st, 3rd or 10th write (its manifest first, then each task's files as
    the task finishes, the table last): the earlier study's files stay byte for byte; a study that succeeds
    replaces them all, its table naming the final folders, not the staging one."""
    from oed.errors import OutputError
    from oed.study import load_study, run_study

    tiny_case(tmp_path, "base.toml")
    study = study_file(tmp_path, "base.toml")
    out = tmp_path / "out"
    first = run_study(load_study(study), output=out, client=study_client, stream=io.StringIO())
    before = files_of(out)
    calls = disk_full_after(monkeypatch, writes)
    with pytest.raises(OutputError, match="the earlier run's results in .* are unchanged"):
        run_study(load_study(study), output=out, client=study_client, overwrite=True, stream=io.StringIO())
    assert files_of(out) == before and [p.name for p in out.iterdir() if p.name.startswith(".")] == []
    assert len(calls) == writes + 1  # it stopped at the failed write
    monkeypatch.setattr(storage, "_write_data", calls.real)
    again = run_study(load_study(study), output=out, client=study_client, overwrite=True, stream=io.StringIO())
    assert [r["results"] for r in again.rows] == [r["results"] for r in first.rows]
    assert all(Path(r["results"]).parent == out for r in again.rows)
    table = json.loads((out / "study.json").read_text())
    assert [r["results"] for r in table["rows"]] == [r["results"] for r in first.rows]
    assert json.loads((out / "manifest.json").read_text())["run_id"] != json.loads(before["manifest.json"])["run_id"]
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []
