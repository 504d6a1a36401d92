"""Plugin discovery: third-party packages are found like the built-ins.

The fixture packages in tests/plugin_fixture (a G-like criterion, plugin
``demo``) and tests/plugin_broken (a hook contract broken, plugin ``broken``)
are really installed with pip, into a temporary directory, offline; `oed` then
runs in a subprocess with that directory on PYTHONPATH, so discovery goes
through the installed package metadata (entry-point group ``oed``) exactly as
for a package from PyPI. Each install happens once per module.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import os
import re
import shutil
import subprocess
import sys
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path

import numpy as np
import pytest

import oed.plugins
from oed.cli import main
from oed.errors import InputError, PluginError
from oed_diffusion.model import Diffusion2D

ROOT = Path(__file__).resolve().parent.parent
TESTS = Path(__file__).resolve().parent
BUILTIN_CRITERIA = ("A", "D", "E", "turing")


def _normalize(name: str) -> str:
    """A distribution name as PEP 503 compares it."""
    return re.sub(r"[-_.]+", "-", name).lower()


def _pip_install(fixture: Path, tmp: Path) -> Path:
    """Install a fixture package into tmp/site offline; return tmp/site."""
    # Build from a copy: a setuptools build in the tree leaves build/ and
    # *.egg-info behind, and the source tree is shared with other work.
    source = tmp / "src"
    shutil.copytree(fixture, source, ignore=shutil.ignore_patterns("__pycache__", "build", "*.egg-info"))
    site = tmp / "site"
    result = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index",
         "--disable-pip-version-check", "--no-input", "--quiet", "--target", str(site), str(source)],
        capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, f"pip install of {fixture.name} failed:\n{result.stdout}\n{result.stderr}"
    return site


def _run(args: list[str], site: Path | None = None, timeout: float = 60) -> subprocess.CompletedProcess:
    """Run `python <args>` from the repository root, with `site` first on PYTHONPATH."""
    env = dict(os.environ)
    if site is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(site), *filter(None, [env.get("PYTHONPATH")])])
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=ROOT, env=env, timeout=timeout)


def _plugin_lines(stdout: str) -> dict[tuple[str, str], str]:
    """`oed plugins` output as {(kind, name): line}."""
    lines, kind = {}, None
    for line in stdout.splitlines():
        if line and not line.startswith(" "):
            kind = line.rstrip(":")
        elif line.strip() and line.strip() != "(none)":
            lines[(kind, line.split()[0])] = line
    return lines


def _package_of(line: str) -> tuple[str, str]:
    """(plugin, package distribution name) from one `oed plugins` line."""
    match = re.search(r"plugin '([^']+)' from (\S+) (\S+)", line)
    assert match, f"no \"plugin '...' from <package> <version>\" in: {line!r}"
    return match.group(1), match.group(2)


@pytest.fixture(scope="module")
def demo_site(tmp_path_factory) -> Path:
    return _pip_install(TESTS / "plugin_fixture", tmp_path_factory.mktemp("demo"))


@pytest.fixture(scope="module")
def broken_site(tmp_path_factory) -> Path:
    return _pip_install(TESTS / "plugin_broken", tmp_path_factory.mktemp("broken"))


@pytest.fixture(scope="module")
def demo_listing(demo_site) -> subprocess.CompletedProcess:
    return _run(["-m", "oed.cli", "plugins"], site=demo_site)


# -- the built-ins are plugins like any other ----------------------------------

def test_builtins_are_entry_points_of_package_oed():
    eps = {ep.name: ep for ep in entry_points(group="oed")}
    for name, module in (("diffusion", "oed_diffusion"), ("criteria", "oed_criteria"), ("vehicles", "oed_vehicles")):
        assert name in eps, f"built-in plugin '{name}' is not an entry point of group 'oed': {sorted(eps)}"
        assert eps[name].value == module
        assert eps[name].dist is not None and _normalize(eps[name].dist.name) == "oed"


def test_oed_plugins_lists_builtins_from_package_oed():
    result = _run(["-m", "oed.cli", "plugins"])
    assert result.returncode == 0, result.stderr
    lines = _plugin_lines(result.stdout)
    assert _package_of(lines[("models", "diffusion2d")]) == ("diffusion", "oed")
    for name in BUILTIN_CRITERIA:
        assert _package_of(lines[("criteria", name)]) == ("criteria", "oed")
    assert ("criteria", "G") not in lines  # the fixture is not installed in this environment


# -- a third-party package, installed ---------------------------------------------

def test_installed_plugin_is_listed_next_to_builtins(demo_listing):
    assert demo_listing.returncode == 0, demo_listing.stderr
    assert demo_listing.stderr == ""
    lines = _plugin_lines(demo_listing.stdout)
    plugin, package = _package_of(lines[("criteria", "G")])
    assert plugin == "demo"
    assert _normalize(package) == "oed-demo-plugin"
    assert "0.0.1" in lines[("criteria", "G")]
    assert "1/lambda_min" in lines[("criteria", "G")]  # the class docstring's summary
    for name in BUILTIN_CRITERIA:
        assert _package_of(lines[("criteria", name)]) == ("criteria", "oed")
    assert _package_of(lines[("models", "diffusion2d")]) == ("diffusion", "oed")


EVALUATE_G = r"""
import json, sys
import numpy as np
from oed.core.criteria import Criterion
from oed.plugins import default_registry

entry = default_registry().get("criteria", "G", "criterion")
criterion = entry.create()
matrices = [np.array(m) for m in json.loads(sys.argv[1])]
print(json.dumps({
    "plugin": entry.plugin,
    "package": entry.package,
    "is_criterion": isinstance(criterion, Criterion),
    "values": [float(criterion.value(m)) for m in matrices],
    "called": float(criterion(matrices[0])),
    "gradient": np.asarray(criterion.gradient(matrices[0])).tolist(),
}))
"""


def test_installed_criterion_evaluates_a_known_matrix(demo_site):
    # M = Q diag(0.5, 2, 7) Q^T: G(M) = 1/lambda_min = 2 and dG/dM = -q q^T / lambda_min^2
    # for the eigenvector q of 0.5; the gradient is also checked by central differences.
    q, _ = np.linalg.qr(np.array([[1.0, 2.0, 0.5], [-1.0, 0.3, 2.0], [0.2, -1.0, 1.0]]))
    m = q @ np.diag([0.5, 2.0, 7.0]) @ q.T
    m = (m + m.T) / 2
    s = np.array([[0.3, -0.2, 0.1], [-0.2, 0.5, 0.4], [0.1, 0.4, -0.6]])  # a symmetric direction
    h = 1e-6
    result = _run(["-c", EVALUATE_G, json.dumps([m.tolist(), (m + h * s).tolist(), (m - h * s).tolist()])], site=demo_site)
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert out["plugin"] == "demo"
    assert _normalize(out["package"].split()[0]) == "oed-demo-plugin"
    assert out["is_criterion"]
    value, plus, minus = out["values"]
    assert value == pytest.approx(2.0, rel=1e-12)
    assert out["called"] == value
    gradient = np.array(out["gradient"])
    expected = -np.outer(q[:, 0], q[:, 0]) / 0.5**2
    np.testing.assert_allclose(gradient, expected, atol=1e-12)
    assert np.trace(gradient @ s) == pytest.approx((plus - minus) / (2 * h), rel=1e-6)


def test_installed_criterion_is_reported_by_evaluate(demo_site):
    # `oed evaluate` reports every installed criterion, the plugin's too.
    result = _run(["-m", "oed.cli", "evaluate", "cases/static_center.toml", "--json"], site=demo_site)
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    fim = np.array(out["fim"])
    assert {*BUILTIN_CRITERIA, "G"} <= set(out["criteria"])
    assert out["criteria"]["G"] == pytest.approx(1.0 / np.linalg.eigvalsh(fim)[0], rel=1e-8)


# -- a broken plugin is named, in one line ------------------------------------------

@pytest.fixture(scope="module")
def broken_listing(broken_site) -> subprocess.CompletedProcess:
    return _run(["-m", "oed.cli", "plugins"], site=broken_site)


def test_broken_plugin_is_named_without_traceback(broken_listing):
    assert broken_listing.returncode not in (0, 2)  # 1: a plugin's fault, not the user's input
    assert "Traceback" not in broken_listing.stderr
    assert broken_listing.stderr.startswith("oed: error: ")
    assert "'broken = oed_broken_plugin'" in broken_listing.stderr  # the entry point
    assert "oed-broken-plugin" in broken_listing.stderr  # its package
    assert "optoins" in broken_listing.stderr  # what is wrong with it
    assert broken_listing.stdout == ""


def test_broken_plugin_error_is_one_line(broken_listing):
    assert len(broken_listing.stderr.strip().splitlines()) == 1, broken_listing.stderr


# -- the other ways a plugin breaks, in-process with a fake entry point ----------------

@pytest.fixture
def extra_entry_point(monkeypatch):
    """Add entry points (name -> module in tests/plugin_broken) to the real ones of group 'oed'."""
    monkeypatch.syspath_prepend(str(TESTS / "plugin_broken"))
    monkeypatch.setattr(sys, "dont_write_bytecode", True)  # leave the source tree clean
    real = list(entry_points(group="oed"))

    def install(name: str, module: str) -> None:
        fake = EntryPoint(name=name, value=module, group="oed")
        monkeypatch.setattr(oed.plugins, "entry_points", lambda group: [*real, fake] if group == "oed" else [])

    oed.plugins.default_registry.cache_clear()
    yield install
    oed.plugins.default_registry.cache_clear()
    for module in [m for m in sys.modules if m == "oed_broken_plugin" or m.startswith("oed_broken_plugin.")]:
        del sys.modules[module]


def test_plugin_that_fails_to_import_is_named(extra_entry_point, capsys):
    extra_entry_point("broken_import", "oed_broken_plugin.import_fails")
    with pytest.raises(PluginError, match=r"entry point 'broken_import = oed_broken_plugin.import_fails'.*"
                                          r"ModuleNotFoundError.*oed_no_such_dependency"):
        oed.plugins.discover()
    assert main(["plugins"]) == 1
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith("oed: error: ") and "broken_import" in captured.err
    assert len(captured.err.strip().splitlines()) == 1, captured.err


def test_plugin_with_misspelt_hook_name_is_named(extra_entry_point):
    extra_entry_point("misspelt", "oed_broken_plugin.misspelt_hook")
    with pytest.raises(PluginError) as info:
        oed.plugins.discover()
    assert "oed_criterion" in str(info.value)  # the misspelt hook
    assert "'misspelt" in str(info.value)  # the entry point


# -- a third party's planner and PDE model, written to the hooks' contracts only -------

STAY_PUT = """\
[model]
name = "diffusion2d"
nx = 12
nt = 12

[[sensors]]
static = [0.3, 0.4]

[[sensors]]
static = [0.7, 0.2]

[design.planner]
name = "stay_put"
"""


def test_installed_planner_runs_through_oed_run(demo_site, tmp_path):
    case = tmp_path / "stay.toml"
    case.write_text(STAY_PUT)
    run = _run(["-m", "oed.cli", "run", "--no-search", str(case), "--json", "-q", "-o", str(tmp_path / "out")], site=demo_site)
    assert run.returncode == 0, run.stderr
    evaluate = _run(["-m", "oed.cli", "evaluate", str(case), "--json"], site=demo_site)
    assert evaluate.returncode == 0, evaluate.stderr
    # sensors kept at their starts: the run's high-fidelity re-check is `oed evaluate` of the case
    np.testing.assert_allclose(json.loads(run.stdout)["fim_hifi"], json.loads(evaluate.stdout)["fim"], rtol=1e-12)


def test_option_to_a_planner_without_options_names_the_field(demo_site, tmp_path):
    case = tmp_path / "stay.toml"
    case.write_text(STAY_PUT.replace("[design.planner]", "[design.transcription]") + "nfe = 3\n")
    run = _run(["-m", "oed.cli", "run", "--no-search", str(case), "-q", "-o", str(tmp_path / "out")], site=demo_site)
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert run.stderr.strip().splitlines() == [
        "oed: error: design.transcription.nfe: unknown option of planner 'stay_put'; allowed: none"]


def test_a_planner_whose_package_is_missing_is_named_in_one_line(demo_site, tmp_path):
    listing = _run(["-m", "oed.cli", "plugins"], site=demo_site)
    assert listing.returncode == 0 and "needs_missing" in listing.stdout  # discovery imports nothing
    case = tmp_path / "missing.toml"
    case.write_text(STAY_PUT.replace('"stay_put"', '"needs_missing"'))
    run = _run(["-m", "oed.cli", "run", "--no-search", str(case), "-q", "-o", str(tmp_path / "out")], site=demo_site)
    assert run.returncode == 1 and "Traceback" not in run.stderr
    assert run.stderr.strip().splitlines() == [
        "oed: error: planner 'needs_missing' (plugin 'demo' from oed-demo-plugin 0.0.1) needs the Python package "
        "'oed_no_such_dependency', which is not installed (pip install oed_no_such_dependency)"]


DECAY = """\
[model]
name = "decay2d"
theta = [1.5, 3.0]

[[sensors]]
name = "a"
sigma = 0.5
static = [0.3, 0.4]

[[sensors]]
name = "b"
waypoints = [[0.2, 0.2], [0.8, 0.6]]
"""


def _decay_fim(theta, sensors):
    """eq. 8 of the analytic field, integrated by scipy's adaptive quadrature (independent of the plugin)."""
    from scipy.integrate import quad

    a, k = theta
    fim = np.zeros((2, 2))
    for path, sigma in sensors:
        def g(t):
            x1, x2 = path(t)
            phi = np.sin(np.pi * x1) * np.sin(np.pi * x2)
            return np.array([phi * (1 - np.exp(-k * t)), phi * a * t * np.exp(-k * t)])
        for i in range(2):
            for j in range(2):
                fim[i, j] += quad(lambda t: g(t)[i] * g(t)[j], 0, 1, epsabs=1e-13)[0] / sigma**2
    return fim


def test_third_party_pde_model_is_evaluated_like_ours(demo_site, tmp_path):
    case = tmp_path / "decay.toml"
    case.write_text(DECAY)
    run = _run(["-m", "oed.cli", "evaluate", str(case), "--json"], site=demo_site)
    assert run.returncode == 0, run.stderr
    expected = _decay_fim((1.5, 3.0), [(lambda t: (0.3, 0.4), 0.5),
                                       (lambda t: (0.2 + 0.6 * t, 0.2 + 0.4 * t), 1.0)])
    # the plugin's trapezoid rule on 400 steps: O(dt^2) ~ 1e-6 relative
    np.testing.assert_allclose(json.loads(run.stdout)["fim"], expected, rtol=1e-5)


def test_third_party_pde_model_is_designed_by_our_planner(demo_site, tmp_path):
    # our pyomo_dae planner on a model it has never seen: the sensors should go where
    # sin(pi x1) sin(pi x2) is largest, the centre, as fast as they may (|u| <= 0.7)
    case = tmp_path / "decay.toml"
    case.write_text(DECAY.replace('waypoints = [[0.2, 0.2], [0.8, 0.6]]', 'static = [0.2, 0.2]') + """
[design]
criterion = "D"

[design.planner]
nfe = 8
ncp = 2
starts = 1
""")
    run = _run(["-m", "oed.cli", "run", "--no-search", str(case), "--json", "-q", "-o", str(tmp_path / "out")], site=demo_site,
               timeout=300)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert out["optimal"], out["status"]
    for name in ("a", "b"):
        end = np.array(out["trajectories"]["sensors"][name][-1])
        assert np.linalg.norm(end - 0.5) < 0.02, (name, end)


# -- declared options: checked at registration, the one check of a case's options -------

class _Options:
    """Plugin objects registered in this process (`discover(extra=...)`)."""

    def __init__(self, planners):
        self.planners = planners

    @oed.hookimpl
    def oed_planners(self):
        return dict(self.planners)


def test_declared_options_are_the_allowed_names_and_types():
    @dataclasses.dataclass(frozen=True)
    class Knobs:
        steps: int = 3
        label: str = "a"

    class Declared:
        Options = Knobs

        def __init__(self, registry, **options):
            self.options = Knobs(**options)

    registry = oed.plugins.discover(extra={"knobs": _Options({"knobs": Declared})})
    built = registry.create("planners", "knobs", "design.planner", {"steps": 5}, registry)
    assert built.options == Knobs(steps=5, label="a")
    with pytest.raises(InputError) as info:
        registry.create("planners", "knobs", "design.planner", {"step": 5}, registry)
    assert info.value.field == "design.planner.step" and "allowed: steps, label" in str(info.value)
    with pytest.raises(InputError) as info:
        registry.create("planners", "knobs", "design.planner", {"steps": "many"}, registry)
    assert info.value.field == "design.planner.steps" and "integer" in str(info.value)


def test_options_that_are_not_a_dataclass_name_the_plugin():
    class Wrong:
        Options = {"steps": int}

    with pytest.raises(PluginError, match=r"planner 'wrong' \(plugin 'wrongly'.*Options must be a dataclass"):
        oed.plugins.discover(extra={"wrongly": _Options({"wrong": Wrong})})


def test_a_plugin_without_options_works_with_a_warning_naming_it_and_takes_no_options():
    """Option names come from the declaration only (no signature is read): an undeclared factory is built
    with its own defaults, and an option given to it is refused naming the key and why."""
    class Undeclared:
        def __init__(self, registry, steps: int = 3):
            self.steps = steps

    with pytest.warns(oed.plugins.PluginOptionsWarning, match=r"planner 'old' \(plugin 'older'.*declares no Options"):
        registry = oed.plugins.discover(extra={"older": _Options({"old": Undeclared})})
    assert registry.create("planners", "old", "design.planner", {}, registry).steps == 3
    with pytest.raises(InputError) as info:
        registry.create("planners", "old", "design.planner", {"steps": 4}, registry)
    assert info.value.field == "design.planner.steps"
    assert "declares no Options" in str(info.value) and "allowed: none" in str(info.value)


def _positional_arguments(kind: str, registry) -> tuple:
    """What a plugin of `kind` takes before its options (as `Registry.create` gives it); a kind not listed
    here fails the test that uses it, so a new kind cannot go unchecked."""
    return {"models": (), "vehicles": (), "strategies": (), "planners": (registry,),
            "simulators": (Diffusion2D, Diffusion2D().nominal_theta), "estimators": (Diffusion2D(),)}[kind]


def _declared_builtins() -> list[tuple[str, str]]:
    """Every built-in plugin that declares options (all kinds that take them; NoOptions declares none)."""
    registry = oed.plugins.default_registry()
    return [(kind, name) for kind in oed.plugins.TAKES_OPTIONS for name in registry.names(kind)
            if registry.get(kind, name, "name").options not in (None, oed.plugins.NoOptions)]


def test_every_plugin_kind_with_options_has_a_builtin_that_declares_them():
    """The check below covers models, vehicles, planners, simulators, estimators and strategies."""
    kinds = {kind for kind, _ in _declared_builtins()}
    assert kinds == {"models", "vehicles", "planners", "simulators", "estimators", "strategies"}


@pytest.mark.parametrize("kind, name", _declared_builtins())
def test_builtin_options_are_declared_once_in_the_options_dataclass(kind, name):
    """A built-in's options are the fields of its `Options` dataclass only: its constructor names none of them
    (no second list of names and defaults to drift apart) and hands every keyword to that dataclass, which
    refuses an unknown one by its own name; built with no options it has the declared defaults."""
    registry = oed.plugins.default_registry()
    entry = registry.get(kind, name, "name")
    fields = {f.name for f in dataclasses.fields(entry.options)}
    parameters = inspect.signature(entry.factory).parameters
    assert not fields & set(parameters), f"{entry.label} repeats {sorted(fields & set(parameters))} in its signature"
    assert any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values())
    args = _positional_arguments(kind, registry)
    with pytest.raises(TypeError, match=rf"^{entry.options.__name__}\.__init__\(\) got an unexpected keyword "
                                        rf"argument 'no_such_option'$"):
        entry.factory(*args, no_such_option=1)
    built = entry.factory(*args)
    if hasattr(built, "options"):
        assert built.options == entry.options()
