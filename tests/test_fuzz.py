"""Fuzzing the command line with malformed and extreme case files.

A seeded generator mutates a valid case (coarse grid, a one-start planner
with a tiny NLP): wrong types, missing keys, huge, tiny and non-finite
numbers, deep nesting, unicode and control characters, unknown keys, empty
arrays and tables, and broken TOML text. Every case goes through
`oed.cli.main` in this process (`evaluate --json` mostly, `plot` and `run`
for some), and must end with exit status 0, 1 or 2, never an exception or a
warning; a failure (1, 2) is one line on stderr; JSON output is strict; no
partial or temporary file is left, and a run refused for bad input leaves no
folder. `OED_MEMORY_LIMIT` is small, so grids the mutations make huge are
refused at once rather than solved.
"""

from __future__ import annotations

import copy
import json
import math
import random
import warnings
from pathlib import Path

import numpy as np
import pytest

from oed.cli import main

SEED = 20240611
CASES = 320
MEMORY_LIMIT = "64MiB"

BASE = {
    "title": "fuzz base",
    "source": "our choice",
    "model": {"name": "diffusion2d", "theta": [0.1, 0.6, 0.8], "forcing": "wave"},
    "grid": {"nx": 6, "nt": 6},
    "horizon": {"tf": 1.0},
    "sensors": [
        {"name": "s1", "static": [0.3, 0.4], "sigma": 0.5},
        {"name": "s2", "waypoints": [[0.2, 0.2], [0.7, 0.6]]},
        {"name": "s3", "times": [0.0, 0.5, 1.0], "points": [[0.5, 0.5], [0.6, 0.5], [0.6, 0.6]]},
    ],
    "actuators": [{"name": "a1", "static": [0.5, 0.5], "amplitude": 10.0, "width": 20.0}],
    "design": {
        "criterion": "D",
        "initial_positions": "fixed",
        "region": {"lower": [0.0, 0.0], "upper": [1.0, 1.0]},
        "vehicle": {"name": "single_integrator", "max_speed": 0.7},
        "planner": {"name": "pyomo_dae", "nfe": 2, "ncp": 1, "starts": 1, "degree": 4, "rank": 2,
                    "max_iter": 30},
    },
}

STRINGS = ["", " ", "D", "free", "fixed", "sensors", "diffusion2d", "static_convex", "\x1b[2J\x1b]0;t\x07", "é",
           "\u202e", "😀", "\x00", "a" * 2000, "nan", "1e9", "[0.5, 0.5]", "../../etc/passwd"]
NUMBERS = [0, -1, 1, 2, -2**63, 2**63 - 1, 10**6, 0.0, -0.0, 1e-308, 5e-324, -1e-308, 1e308, -1e308, 1e300,
           1e-300, 0.5, 1.5, -0.5, math.nan, math.inf, -math.inf, 3.14159, 1e12, 1e-12]


def hostile_value(rng: random.Random, depth: int = 0):
    kind = rng.choice(["number", "number", "string", "bool", "list", "table", "deep", "empty"])
    if kind == "number":
        return rng.choice(NUMBERS)
    if kind == "string":
        return rng.choice(STRINGS)
    if kind == "bool":
        return rng.random() < 0.5
    if kind == "list" and depth < 3:
        return [hostile_value(rng, depth + 1) for _ in range(rng.choice([0, 1, 2, 3]))]
    if kind == "table" and depth < 3:
        return {rng.choice(["name", "x", "static", "nx", "é"]): hostile_value(rng, depth + 1)}
    if kind == "deep":
        return Deep(rng.choice([5, 50, 500, 5000]), rng.choice(["array", "table"]), rng.choice(["0.5", '"x"', "[]"]))
    return rng.choice([[], {}])


class Deep:
    """A value nested `depth` times (rendered as TOML text directly: no recursion in the generator)."""

    def __init__(self, depth: int, kind: str, inner: str):
        self.depth, self.kind, self.inner = depth, kind, inner

    def toml(self) -> str:
        if self.kind == "array":
            return "[" * self.depth + self.inner + "]" * self.depth
        return "{a = " * self.depth + self.inner + "}" * self.depth


def locations(data, prefix=()):
    """Every (container, key) in the structure, for mutation."""
    items = data.items() if isinstance(data, dict) else enumerate(data)
    for key, value in list(items):
        yield data, key
        if isinstance(value, (dict, list)):
            yield from locations(value, prefix + (key,))


def mutate(data: dict, rng: random.Random) -> dict:
    data = copy.deepcopy(data)
    for _ in range(rng.choice([1, 1, 2, 3])):
        spots = list(locations(data))
        container, key = rng.choice(spots)
        action = rng.random()
        if action < 0.5:
            container[key] = hostile_value(rng)
        elif action < 0.65 and isinstance(container, dict):
            del container[key]
        elif action < 0.8 and isinstance(container, dict):
            container[rng.choice(["colour", "nxx", "sigma", "static", "name", "é\x1b"])] = hostile_value(rng)
        elif isinstance(container, list):
            if rng.random() < 0.5 and container:
                container.append(copy.deepcopy(rng.choice(container)))  # e.g. a duplicate sensor
            elif container:
                container.pop(rng.randrange(len(container)))
        else:
            value = container[key]
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                container[key] = rng.choice([value * 10**rng.choice([3, 100, 300]), -value, value + 1e-9])
            else:
                container[key] = hostile_value(rng)
    return data


COSTLY = {"starts", "max_iter", "nfe", "ncp", "degree", "rank"}


def numbers_of(data):
    """Every (container, key) holding a number."""
    return [(c, k) for c, k in locations(data)
            if isinstance(c[k], (int, float)) and not isinstance(c[k], bool)]


def stretch(data: dict, rng: random.Random) -> dict:
    """Numbers pushed to extremes that may still be valid: the numerics' edge cases, not the validation's."""
    data = copy.deepcopy(data)
    for _ in range(rng.choice([1, 2, 3])):
        container, key = rng.choice(numbers_of(data))
        value = container[key]
        choice = rng.random()
        if key in COSTLY and choice < 0.75:  # valid but slow (1000 starts): made small or invalid instead
            container[key] = rng.choice([0, 1, -value, 2**63 - 1])
        elif choice < 0.5:
            container[key] = type(value)(value * 10 ** rng.choice([-12, -6, -3, -1, 1, 2, 3, 6, 12]))
        elif choice < 0.75:
            container[key] = rng.choice([0.0, 1.0, 1 - 1e-15, 1e-15, 2, 1])
        else:
            container[key] = value + rng.choice([-1, 1]) * 10 ** rng.choice([-15, -9, -3])
    return data


def toml_value(value) -> str:
    if isinstance(value, Deep):
        return value.toml()
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf") if math.isinf(value) else repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # its escapes (\", \\, \n, \uXXXX) are TOML's too
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return "{" + ", ".join(f"{json.dumps(str(k))} = {toml_value(v)}" for k, v in value.items()) + "}"


def to_toml(data: dict) -> str:
    return "".join(f"{json.dumps(str(k))} = {toml_value(v)}\n" for k, v in data.items())


def break_text(text: str, rng: random.Random) -> str:
    cut = rng.randrange(len(text))
    return rng.choice([text[:cut], text[:cut] + rng.choice(["[", "]]", "=", '"', "\\", "\x00", "\ud800"]) + text[cut:],
                       text + text.splitlines()[0] + "\n", text.replace("=", "", 1)])


def generate(count: int, seed: int):
    rng = random.Random(seed)
    for k in range(count):
        data = stretch(BASE, rng) if rng.random() < 0.4 else mutate(BASE, rng)
        text = to_toml(data)
        if rng.random() < 0.1:
            text = break_text(text, rng)
        command = rng.choices(["evaluate", "plot", "run"], weights=[70, 12, 18])[0]
        yield k, command, text


def test_the_generator_starts_from_a_valid_case(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("OED_MEMORY_LIMIT", MEMORY_LIMIT)
    case = tmp_path / "base.toml"
    case.write_text(to_toml(BASE))
    assert main(["evaluate", str(case), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["criteria"]["D"] is not None
    assert main(["run", "--no-search", str(case), "-q", "-o", str(tmp_path / "out")]) == 0
    assert json.loads((tmp_path / "out" / "design.json").read_text())["optimal"] is True


def _no_partial_files(folder: Path, where: str) -> None:
    for p in folder.rglob("*"):
        assert not p.name.endswith(".tmp"), f"{where}: temporary file left: {p}"
        assert p.name != ".oed.lock", f"{where}: run lock left: {p}"
        if p.suffix == ".json":
            json.loads(p.read_text())
        elif p.suffix == ".npz":
            with np.load(p) as data:
                assert data.files, where
        elif p.suffix == ".png":
            data = p.read_bytes()
            assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[-8:-4] == b"IEND", f"{where}: partial {p}"


def overflowing(count: int = 3):
    """Valid case files whose solve leaves double precision (sources of amplitude 1e200 to 1e300): the numeric
    failures (exit 1) the random mutations almost never reach."""
    for k, (where, key, value) in enumerate([("model", "wave_amplitude", 1e300), ("model", "wave_amplitude", 1e200),
                                             ("actuators", "amplitude", 1e300)][:count]):
        data = copy.deepcopy(BASE)
        target = data[where][0] if where == "actuators" else data[where]
        target[key] = value
        yield CASES + k, "evaluate", to_toml(data)


def test_malformed_and_extreme_case_files(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("OED_MEMORY_LIMIT", MEMORY_LIMIT)
    seen = {0: 0, 1: 0, 2: 0}
    for k, command, text in [*generate(CASES, SEED), *overflowing()]:
        work = tmp_path / f"c{k}"
        work.mkdir()
        case = work / "case.toml"
        case.write_text(text, encoding="utf-8", errors="surrogatepass")
        where = f"case {k} ({command}):\n{text[:3000]}"
        argv = {"evaluate": ["evaluate", str(case), "--json"],
                "plot": ["plot", str(case), "-o", str(work / "plot.png")],
                "run": ["run", "--no-search", str(case), "-q", "--json", "-o", str(work / "out")]}[command]
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            code = main(argv)  # an exception here fails the test with the case in the traceback
        captured = capsys.readouterr()
        assert code in (0, 1, 2), where
        seen[code] += 1
        assert not caught, f"{where}\nwarnings: {[str(w.message) for w in caught]}"
        assert "Traceback" not in captured.err, where
        if code == 0:
            assert captured.err == "", f"{where}\n{captured.err}"
            if command != "plot":
                assert len(captured.out.splitlines()) == 1, where
                json.loads(captured.out, parse_constant=lambda token: pytest.fail(f"{where}: {token} in JSON"))
        else:
            assert captured.out == "", f"{where}\n{captured.out}"
            lines = captured.err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("oed: error: "), f"{where}\n{captured.err}"
            assert "np." not in lines[0] and len(lines[0]) < 2000, f"{where}\n{captured.err}"  # plain, readable
        if command == "run" and code == 2:
            assert not (work / "out").exists(), f"{where}: a refused run left its folder"
        if command == "plot" and code != 0:
            assert not (work / "plot.png").exists(), where
        _no_partial_files(work, where)
    # every outcome is reached: valid cases, many kinds of bad input, and the numeric failures of overflowing()
    assert seen[2] > CASES / 2 and seen[0] >= 10 and seen[1] >= 3, seen


# -- the [online] table: mutated, then the experiment built (every field checked, nothing solved) ---------------

ONLINE_BASE = {
    **{k: v for k, v in BASE.items() if k not in ("actuators",)},
    "online": {"theta_true": [0.15, 0.5, 0.7], "replan_every": 0.25, "sample_every": 0.05, "latency": 0, "seed": 0,
               "strategy": "interlaced", "simulator": {"name": "pde", "grid": {"nx": 8, "nt": 12}, "noise": True},
               "estimator": {"name": "least_squares", "xtol": 1e-8, "max_evaluations": 20}},
}
ONLINE_CASES = 120


def mutate_online(rng: random.Random) -> dict:
    data = copy.deepcopy(ONLINE_BASE)
    online = data["online"]
    for _ in range(rng.choice([1, 1, 2])):
        spots = list(locations(online))
        container, key = rng.choice(spots)
        choice = rng.random()
        if choice < 0.45:
            container[key] = hostile_value(rng)
        elif choice < 0.6 and isinstance(container, dict):
            del container[key]
        elif choice < 0.75 and isinstance(container, dict):  # stray keys, internal names among them
            container[rng.choice(["nominal", "horizon", "theta0", "seed", "sample_every", "nx", "colour"])] = \
                hostile_value(rng)
        elif isinstance(container.get(key) if isinstance(container, dict) else container[key], (int, float)):
            container[key] = rng.choice([1e-9, 1e-5, 1e-3, 1e6, 0, -1, 100_000, 2**63 - 1, 0.5])
        else:
            container[key] = hostile_value(rng)
    return data


def test_malformed_online_tables_are_refused_before_any_solve(tmp_path, monkeypatch):
    """Every mutation either builds an experiment or is one InputError naming an online field; no PDE is solved,
    no warning is raised, and no message shows a numpy repr or lists an internal argument as an option."""
    from oed.api import parse_case
    from oed.errors import InputError
    from oed.closedloop.experiment import build_experiment
    from oed.plugins import default_registry
    from oed_diffusion.model import Diffusion2D

    monkeypatch.setenv("OED_MEMORY_LIMIT", MEMORY_LIMIT)

    def solve(*args, **kwargs):
        raise AssertionError("a PDE was solved while the experiment was only being built")

    monkeypatch.setattr(Diffusion2D, "solve", solve)
    registry = default_registry()
    rng = random.Random(SEED + 1)
    outcomes = {"built": 0, "refused": 0}
    for k in range(ONLINE_CASES):
        data = mutate_online(rng)
        text = to_toml(data)
        where = f"online case {k}:\n{text}"
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                case = parse_case(text, "fuzz", registry, check_design=False)
                build_experiment(case, registry)
                outcomes["built"] += 1
            except InputError as exc:
                outcomes["refused"] += 1
                message = str(exc)
                assert "np." not in message and "\n" not in message, where
                if "allowed:" in message:
                    assert not {"theta0", "horizon", "seed", "sample_every", "actuators"} & set(
                        message.split("allowed: ")[1].split(", ")), f"{where}\n{message}"
        assert not caught, f"{where}\nwarnings: {[str(w.message) for w in caught]}"
    assert outcomes["built"] >= 5 and outcomes["refused"] > ONLINE_CASES / 2, outcomes


# -- damaged checkpoints: random truncations and changed bytes --------------------------------------------------

def test_randomly_damaged_checkpoints_are_one_input_error(tmp_path):
    from oed.io import storage
    from oed.errors import InputError
    from oed.closedloop.online_run import CHECKPOINT, FORMAT, read_checkpoint

    meta = {"format": FORMAT, "case_text": "title = 'x'", "case_name": "x", "case_path": "x.toml", "seed": 0}
    path = storage.write_npz(tmp_path / CHECKPOINT, _state=np.array(storage.dumps({"meta": meta, "state": {}})),
                             data_values=np.arange(300.0))
    good = path.read_bytes()
    rng = random.Random(SEED + 2)
    refused = 0
    for k in range(200):
        data = bytearray(good)
        if k % 3 == 0:
            data = data[: rng.randrange(len(data))]
        else:
            for _ in range(rng.choice([1, 2, 8])):
                data[rng.randrange(len(data))] = rng.randrange(256)
        path.write_bytes(bytes(data))
        try:
            read_checkpoint(tmp_path)
        except InputError as exc:
            refused += 1
            assert exc.field == "--resume" and str(path) in exc.message, exc
    assert refused >= 100, refused
