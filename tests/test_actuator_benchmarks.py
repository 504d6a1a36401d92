"""The scripts that make docs/actuators.md run end to end (coarse grid, one start: seconds)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))


def test_table1_benchmark_quick(tmp_path):
    import bench_table1

    # two starts, so that the second one is the stacked start, and every start polished
    assert bench_table1.main(["--quick", "--cells", "1x1,1x2", "--option", "starts=2", "--option", "polish_margin=1e9",
                              "-o", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "table.json").read_text())
    cells = {c["cell"]: c for c in data["cells"]}
    assert set(cells) == {"case1_1act", "case1_2act"}
    for c in cells.values():
        assert c["optimal"] and c["projected_gradient_norm"] is not None
        assert c["reduced_model"]["fim_error"] > 0  # measured against the full PDE
    step = data["comparisons"]["actuator_steps"]
    assert step == []  # one setup with only 1 and 2 actuators: no complete row
    text = (tmp_path / "table.md").read_text()
    assert f"| 1 | {cells['case1_1act']['psi_hifi']:.4f} (15.991) |" in text  # the paper's value beside ours
    # the two-actuator cell is at least as good as both actuators on the one-actuator path (M = 4 M_1)
    assert cells["case1_2act"]["psi_hifi"] <= cells["case1_1act"]["psi_hifi"] - 3 * 1.3862943611198906 + 1e-2


def test_joint_benchmark_quick(tmp_path):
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
    assert (tmp_path / "fig2a_sensors_1act" / "design.png").exists()
