"""A robust design's per-sample work fanned out on Dask gives the numbers of the sequential run.

Truth: the sequential run itself (the same seeded global phase at every sample, in this process), against which the
references Psi*(theta_k), the held-out Psi*(theta) and the robust design are compared exactly (1e-12); and the
scheduler's task stream, which shows that a robust case run by `oed study` submitted one task per sample.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from distributed import get_task_stream

import oed
from oed.design import robust
from oed.design.search import SearchOptions
from oed.study import load_study, run_study

CASE = """
title = "robust fan-out test"
[model]
name = "diffusion2d"
theta = [0.1, 0.6, 0.8]
forcing = "wave"
[grid]
nx = 13
nt = 20
[horizon]
tf = 1.0
[[sensors]]
name = "s1"
static = [0.1, 0.2]
[[sensors]]
name = "s2"
static = [0.1, 0.8]
[design]
criterion = "D"
initial_positions = "fixed"
[design.vehicle]
name = "single_integrator"
max_speed = 0.7
[design.robust]
distribution = "uniform"
low = [0.05, 0.2, 0.4]
high = [0.15, 1.0, 1.2]
samples = 3
seed = 0
aggregate = "worst"
relative = true
[design.search]
starts = 6
followed = 3
converge = 2
hops = 0
polish = 1
"""
SEARCH = SearchOptions(starts=6, followed=3, converge=2, hops=0, polish=1)


def test_references_on_the_client_equal_the_sequential_ones(client):
    p = oed.design_problem(oed.parse_case(CASE))
    here = robust.references(p, SEARCH)
    there = robust.references(oed.design_problem(oed.parse_case(CASE)), SEARCH, client)
    assert here.shape == (3,) and np.all(np.isfinite(here))
    np.testing.assert_array_equal(there, here)
    fresh = robust.fresh_samples(p, seed=1, count=4)
    np.testing.assert_array_equal(robust.fresh_references(p, fresh, SEARCH, client),
                                  robust.fresh_references(p, fresh, SEARCH))


def test_robust_design_on_the_client_equals_the_sequential_one(client):
    c = oed.parse_case(CASE)
    here = oed.optimize(c, search=SEARCH, progress=False)
    there = oed.optimize(c, search=SEARCH, client=client, progress=False)
    for key in ("value", "nominal_value"):
        assert there.robust[key] == pytest.approx(here.robust[key], abs=1e-12)
    np.testing.assert_allclose(there.robust["reference"], here.robust["reference"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(there.robust["per_sample"], here.robust["per_sample"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(there.plan.positions, here.plan.positions, rtol=0, atol=1e-12)


def test_a_study_of_robust_cases_fans_their_samples_out_on_its_cluster(tmp_path, client):
    """Three robust tasks on two workers (one waits for a worker while the others fan out): each task's design
    equals the same case run alone, and the scheduler ran one reference task per planning sample."""
    (tmp_path / "base.toml").write_text(CASE)
    (tmp_path / "study.toml").write_text('base = "base.toml"\ncommand = "run"\n[sweep]\n'
                                         '"design.robust.seed" = [0, 1, 2]\n')
    with get_task_stream(client) as stream:
        result = run_study(load_study(tmp_path / "study.toml"), output=tmp_path / "out", client=client, stream=None)
    assert result.failed == 0 and len(result.rows) == 3
    keys = [str(t["key"]) for t in stream.data]
    assert sum("best_psi" in k for k in keys) == 3 * 3  # K = 3 samples per task
    for row in result.rows:
        seed = row["values"]["design.robust.seed"]
        alone = oed.optimize(oed.parse_case(CASE.replace("seed = 0", f"seed = {seed}")), progress=False)
        saved = json.loads((Path(row["results"]) / "design.json").read_text())["robust"]
        assert saved["value"] == pytest.approx(alone.robust["value"], abs=1e-12)
        np.testing.assert_allclose(saved["reference"], alone.robust["reference"], rtol=0, atol=1e-12)
