"""The scripts that make docs/actuators.md run end to end (coarse grid, one start: seconds)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TABLE1 = ROOT / "cases" / "table1"
QUICK_GRID = {"nx": 14, "nt": 24}  # bench_table1.py --quick
QUICK_JOINT_GRID = {"nx": 12, "nt": 20}  # joint_designs.py --quick
sys.path.insert(0, str(ROOT / "benchmarks"))

from oed.cli import main  # noqa: E402
from support import given_actuators_case, modal_g_error  # noqa: E402


def test_table1_benchmark_quick(tmp_path, capsys):
    import bench_table1

    # two starts, so that the second one is the stacked start, and every start polished
    assert bench_table1.main(["--quick", "--cells", "1x1,1x2", "--option", "starts=2", "--option", "polish_margin=1e9",
                              "-o", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "table.json").read_text())
    cells = {c["cell"]: c for c in data["cells"]}
    assert set(cells) == {"case1_1act", "case1_2act"}
    for c in cells.values():
        assert c["optimal"] and c["projected_gradient_norm"] is not None
        # the reported truncation error of the 12-mode model, measured again along the final paths (the
        # report's are the NLP's paths before the polish): the same size
        design = json.loads((tmp_path / c["cell"] / "design.json").read_text())
        given = given_actuators_case(TABLE1 / f"{c['cell']}.toml", design["trajectories"],
                                     tmp_path / f"{c['cell']}_given.toml", model=QUICK_GRID)
        assert 0.5 < modal_g_error(given, 12) / c["reduced_model"]["modal_g_error"] < 2
    step = data["comparisons"]["actuator_steps"]
    assert step == []  # one setup with only 1 and 2 actuators: no complete row
    text = (tmp_path / "table.md").read_text()
    assert f"| 1 | {cells['case1_1act']['psi_hifi']:.4f} (15.991) |" in text  # the paper's value beside ours
    # both actuators on the one-actuator design's path give M = 4 M_1 exactly (the field is linear in the
    # source): Psi_D = Psi_D(1) - 3 log 4, by `oed evaluate`. (That the two-actuator cell is at least as good
    # holds by construction: its last start is this stacked design.)
    one = json.loads((tmp_path / "case1_1act" / "design.json").read_text())["trajectories"]
    stacked = {"times": one["times"], "actuators": {"a1": one["actuators"]["a1"], "a2": one["actuators"]["a1"]}}
    given = given_actuators_case(TABLE1 / "case1_2act.toml", stacked, tmp_path / "stacked.toml", model=QUICK_GRID)
    capsys.readouterr()  # the benchmark's own lines
    assert main(["evaluate", str(given), "--json"]) == 0
    psi_stacked = json.loads(capsys.readouterr().out)["criteria"]["D"]
    assert psi_stacked == pytest.approx(cells["case1_1act"]["psi_hifi"] - 3 * math.log(4), abs=1e-9)


def test_joint_benchmark_quick(tmp_path, capsys):
    import joint_designs

    assert joint_designs.main(["--quick", "--starts", "1", "--segments", "4", "--cases", "fig2a_sensors_1act",
                               "-o", str(tmp_path)]) == 0
    row = json.loads((tmp_path / "joint.json").read_text())["cases"][0]
    joint = row["joint"]["psi_hifi"]
    # the joint optimum is never worse than any one-role design or the alternation (it starts from it)
    for key in ("actuators_only", "sensors_only", "alternation"):
        assert joint <= row[key]["psi_hifi"] + 1e-9
    stages = [s["psi_hifi"] for s in row["alternation"]["stages"]]
    assert row["alternation"]["psi_hifi"] == pytest.approx(min(stages))
    # the joint design the benchmark keeps (design.json beside its picture) is the one in its table: both roles'
    # paths, through the model's own solve and eq. 8 (`oed evaluate`, no planner), give the tabled Psi_D
    saved = json.loads((tmp_path / "fig2a_sensors_1act" / "design.json").read_text())["trajectories"]
    assert set(saved["sensors"]) == {"s1", "s2", "s3"} and set(saved["actuators"]) == {"a1"}
    given = given_actuators_case(ROOT / "cases" / "joint" / "fig2a_sensors_1act.toml", saved, tmp_path / "given.toml",
                                 model=QUICK_JOINT_GRID)
    capsys.readouterr()  # the benchmark's own lines
    assert main(["evaluate", str(given), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["criteria"]["D"] == pytest.approx(joint, rel=1e-9)
