"""Figures drawn by the helper process of `oed run` (`oed.plotting.FigureWriter`).

Truth: the same picture drawn in this process (Agg renders deterministically, so the files are equal byte for
byte), and the file being written when the helper has been killed.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np

from oed.core.geometry import Path as Trajectory, Window
from oed.plotting import FigureWriter, draw_field_picture, field_picture
from oed_diffusion.model import Diffusion2D

HELPER = textwrap.dedent('''
    import os, pickle, signal, sys
    from oed.plotting import FigureWriter
    picture = pickle.loads(open(sys.argv[1], "rb").read())
    with FigureWriter() as writer:
        print("helper" if writer.in_helper else "here")
        writer.write(picture, sys.argv[2])
        if writer.in_helper:  # the helper killed: the next figure is drawn here
            os.kill(writer.helper_pid, signal.SIGKILL)
        writer.write(picture, sys.argv[3])
        print("helper" if writer.in_helper else "here")
''')


def picture():
    model = Diffusion2D(nx=14, nt=24)
    solution = model.solve(None, 1.0)
    paths = [Trajectory(np.array([0.0, 1.0]), np.array([[0.1, 0.1], [0.6, 0.5]])),
             Trajectory(np.array([0.0, 1.0]), np.array([[0.7, 0.2], [0.7, 0.2]]))]
    return field_picture(solution, paths, title="two sensors", window=Window(0.0, 1.0))


def test_the_helper_process_writes_the_figure_drawn_here(tmp_path):
    """From a process with one thread (as `oed run` starts), the helper draws the picture: the file equals the
    one drawn in this process; after the helper is killed the next one is still written, drawn there."""
    import pickle

    shown = picture()
    (tmp_path / "picture.pkl").write_bytes(pickle.dumps(shown))
    here = tmp_path / "here.png"
    draw_field_picture(shown, here)
    env = {**os.environ, "MPLBACKEND": "Agg"}
    out = subprocess.run([sys.executable, "-c", HELPER, str(tmp_path / "picture.pkl"), str(tmp_path / "a.png"),
                          str(tmp_path / "b.png")], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    expect_helper = sys.platform.startswith("linux") and (os.cpu_count() or 1) > 1
    assert out.stdout.split() == (["helper", "here"] if expect_helper else ["here", "here"])
    assert (tmp_path / "a.png").read_bytes() == here.read_bytes()
    assert (tmp_path / "b.png").read_bytes() == here.read_bytes()


def test_a_process_with_threads_draws_here(tmp_path):
    """A fork would copy other threads mid-work: with a second thread running, the picture is drawn here, and the
    file is the very picture `draw_field_picture` draws (byte for byte)."""
    import threading

    shown = picture()
    draw_field_picture(shown, tmp_path / "reference.png")
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    try:
        with FigureWriter() as writer:
            assert not writer.in_helper
            writer.write(shown, tmp_path / "p.png")
    finally:
        stop.set()
        other.join()
    assert (tmp_path / "p.png").read_bytes() == (tmp_path / "reference.png").read_bytes()
