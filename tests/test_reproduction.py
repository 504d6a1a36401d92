"""The published cases end to end through the command line (slow: about 30 s each).

The paper reports no Psi values for Fig. 2; it reports that in Fig. 2b two
sensors share a trajectory, and that the sensors follow the wave along x1.
These are checked (the shared trajectory as one of the local optima we find),
along with status, the high-fidelity re-check and the gain over sensors that
stay at their starts.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from oed.core.fim import fisher_information
from oed.core.fleet import Path as SensorPath, Sensor
from oed_diffusion.model import Diffusion2D
from support import criteria_values

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def run(case: str, out: Path, *flags: str) -> dict:
    """`oed run` on a published case; without flags the planner's own starts (the values the docs quote)."""
    done = subprocess.run([sys.executable, "-m", "oed.cli", "run", str(ROOT / "cases" / case), *(flags or ("--no-search",)),
                           "--json", "-q", "-o", str(out)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def evaluate(case: str) -> dict:
    done = subprocess.run([sys.executable, "-m", "oed.cli", "evaluate", str(ROOT / "cases" / case), "--json"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


@pytest.fixture(scope="module")
def fig2a(tmp_path_factory):
    return run("fig2a.toml", tmp_path_factory.mktemp("fig2a"), "--search")  # the global phase, as by default


@pytest.fixture(scope="module")
def fig2a_planner(tmp_path_factory):
    return run("fig2a.toml", tmp_path_factory.mktemp("fig2a_planner"))  # the Pyomo.dae planner's own 4 starts


@pytest.fixture(scope="module")
def fig2b(tmp_path_factory):
    return run("fig2b.toml", tmp_path_factory.mktemp("fig2b"))


def test_fig2a(fig2a, fig2a_planner):
    assert fig2a["status"] == "Solve_Succeeded" and fig2a["optimal"]
    static = evaluate("fig2a.toml")["criteria"]["D"]  # the same sensors kept at their starts
    assert fig2a["criteria_hifi"]["D"] < static - 5  # measured 3.675 against 10.50
    assert abs(fig2a["criteria_nlp"]["D"] - fig2a["criteria_hifi"]["D"]) < 5e-3
    # sensors on a box with no distances, the cheap model the solved field: the global phase's refined optimum
    # is the design, no NLP built; never worse than the Pyomo.dae planner's own starts (measured 3.675371)
    polish = fig2a["info"]["polish"]
    assert polish["by"] == "global phase" and polish["converged"] and fig2a["iterations"] == polish["iterations"] > 0
    assert "setup" not in fig2a["timings"]
    assert fig2a_planner["status"] == "Solve_Succeeded"
    assert fig2a["criteria_hifi"]["D"] <= fig2a_planner["criteria_hifi"]["D"] + 1e-6
    paths = np.array(list(fig2a["trajectories"]["sensors"].values()))
    np.testing.assert_allclose(paths[:, 0], [[0.1, 0.1], [0.1, 0.5], [0.1, 0.9]], atol=1e-9)
    # the sensors follow the wave 20 exp(-50 (x1 - t)^2) along x1 (section 6.3)
    assert np.all(paths[:, -1, 0] > 0.6)
    # design.npz holds the design: the FIM along its paths, from a new solve and eq. 8, gives the reported Psi
    saved = np.load(fig2a["files"]["npz"])
    sensors = [Sensor(SensorPath(saved["times"], p), 1.0) for p in saved["positions"]]
    fim = fisher_information(Diffusion2D().solve(saved["theta"], 1.0), sensors)
    assert criteria_values(fim)["D"] == pytest.approx(fig2a["criteria_hifi"]["D"], abs=1e-9)


def test_fig2b_free_starts_and_the_shared_trajectory(fig2a, fig2b):
    """Paper: in Fig. 2b two sensors share a trajectory.

    Ours: that design is a local optimum (found by most starts), but the best start finds a
    design with three distinct paths that is better, on the default and on a 3x finer grid.
    """
    assert fig2b["status"] == "Solve_Succeeded"
    # free starts can only help (measured 3.535 against 3.675)
    assert fig2b["criteria_hifi"]["D"] <= fig2a["criteria_hifi"]["D"] + 1e-6
    sharing = [r for r in fig2b["starts"] if r["optimal"] and r["shared_trajectories"]]
    assert sharing, "no optimal start has two sensors on one trajectory"
    assert all(r["criterion_hifi"] >= fig2b["criteria_hifi"]["D"] - 1e-9 for r in fig2b["starts"] if r["optimal"])
    # the README's claim: the best of the 8 starts has three distinct paths (3.535), the paper's shared one is not
    assert not fig2b["shared_trajectories"], "the best design shares a trajectory: the README's Fig. 2b rows are stale"
    # the best and the best sharing design, re-evaluated on a grid 3x finer in space and time
    fine = Diffusion2D(nx=180, nt=360).solve([0.1, 0.6, 0.8], 1.0)
    folder = Path(fig2b["files"]["json"]).parent / "starts"

    def fine_d(start: int) -> float:
        data = np.load(folder / f"start{start}.npz")
        sensors = [Sensor(SensorPath(data["times"], p), 1.0) for p in data["positions"]]
        return criteria_values(fisher_information(fine, sensors))["D"]

    best = min((r for r in fig2b["starts"] if r["optimal"]), key=lambda r: r["criterion_hifi"])
    shared = min(sharing, key=lambda r: r["criterion_hifi"])
    gap_default = shared["criterion_hifi"] - best["criterion_hifi"]  # measured 7.7e-3
    gap_fine = fine_d(shared["start"]) - fine_d(best["start"])  # measured 7.9e-3 (3.53835 - 3.53047)
    assert gap_default > 0 and gap_fine > 0.5 * gap_default
