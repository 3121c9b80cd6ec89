"""What an installation without extras can do, and pyproject.toml against the code.

* ``pyproject.toml`` names every third-party module that ``birl/`` imports, with a minimum
  version; torch, dask/distributed and SUMO only in their extras (``trpo``, ``experiments``,
  ``sumo``), which ``all`` gathers.
* ``import birl.experiments`` (and the other core packages) loads neither torch nor dask.
* With torch, dask, distributed and SUMO hidden (``PathFinder`` made blind to them, so
  that their import fails as if they were not installed), the core imports, ``birl-trpo`` is left
  out of the registry and asking for it, for ``birl.inference.solvers.trpo`` or for a sweep on Dask
  workers names the ``pip install 'birl[...]'`` that installs it; the README's exact-solver
  quickstart runs (slow).
* The README's section "Your own simulator" runs as written (slow), and a
  ``MonteCarloTransitionModel`` passed where a transition array is expected says to pass
  ``model.problem()``.
"""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
README = (ROOT / "README.md").read_text()

#: module → distribution where the names differ
DISTRIBUTION = {"sumo": "eclipse-sumo", "traci": "eclipse-sumo"}
#: the optional modules and the extra that installs each
EXTRAS = {"torch": "trpo", "dask": "experiments", "distributed": "experiments", "sumo": "sumo"}
HIDE = textwrap.dedent("""
    import importlib.machinery

    _find_spec = importlib.machinery.PathFinder.find_spec

    def _not_installed(name, path=None, target=None):  # as if these were not on sys.path
        if name.split(".")[0] in ("torch", "dask", "distributed", "sumo", "traci"):
            return None
        return _find_spec(name, path, target)

    importlib.machinery.PathFinder.find_spec = staticmethod(_not_installed)
    import sys
""")


def _python(code: str, timeout: float = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, JAX_PLATFORMS="cpu", MPLBACKEND="Agg")
    return subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        env=env,
    )


def _requirement_name(req: str) -> str:
    return re.split(r"[\s<>=!~;\[]", req, maxsplit=1)[0].lower().replace("_", "-")


def _third_party_imports() -> dict[str, set[str]]:
    """Top-level module → the files of ``birl/`` importing it (standard library left out)."""
    found: dict[str, set[str]] = {}
    for path in (ROOT / "birl").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top != "birl" and top not in sys.stdlib_module_names:
                    found.setdefault(top, set()).add(str(path.relative_to(ROOT)))
    return found


def test_every_imported_module_is_a_dependency_with_a_minimum():
    project = PYPROJECT["project"]
    core = {_requirement_name(r): r for r in project["dependencies"]}
    extras = project["optional-dependencies"]
    for module, files in sorted(_third_party_imports().items()):
        dist = DISTRIBUTION.get(module, module).replace("_", "-")
        if module in EXTRAS or module == "traci":
            extra = EXTRAS.get(module, "sumo")
            names = {_requirement_name(r) for r in extras[extra]}
            assert dist not in core, f"{dist} is optional (extra {extra}) but a core dependency"
            assert dist in names, f"{dist} ({sorted(files)}) missing from the {extra} extra"
        else:
            assert dist in core, f"{module} is imported by {sorted(files)} but not a dependency"
    for req in [*project["dependencies"], *(r for rs in extras.values() for r in rs)]:
        if not req.startswith("birl["):
            assert ">=" in req, f"{req!r} has no minimum version"
            assert "<" not in req.replace("<=", "<"), f"{req!r} caps the version"


def test_extras_pins_and_licence():
    project = PYPROJECT["project"]
    extras = project["optional-dependencies"]
    assert {"trpo", "experiments", "sumo", "all", "dev"} <= set(extras)
    assert extras["all"] == ["birl[trpo,experiments,sumo]"]
    dev = {_requirement_name(r) for r in extras["dev"]}
    assert {"nbconvert", "nbclient", "ipykernel", "ipywidgets", "pytest"} <= dev
    # xr.DataTree and xr.open_datatree (birl.reports) arrived in xarray 2024.10
    (xarray,) = [r for r in project["dependencies"] if _requirement_name(r) == "xarray"]
    assert tuple(map(int, xarray.split(">=")[1].split("."))) >= (2024, 10)
    assert isinstance(project["license"], str), "use an SPDX expression, not the table"
    import birl

    assert birl.__version__ == project["version"]


def test_core_imports_load_neither_torch_nor_dask():
    code = textwrap.dedent("""
        import sys
        import birl, birl.models, birl.inference, birl.reports, birl.experiments, birl.cli
        import birl.experiments.methods
        assert "birl-trpo" in birl.experiments.METHODS, birl.experiments.UNAVAILABLE
        print(sorted(m for m in ("torch", "dask", "distributed", "sumo") if m in sys.modules))
    """)
    result = _python(code)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == "[]", result.stdout


def test_without_extras_the_core_runs_and_names_the_extra(tmp_path):
    code = HIDE + textwrap.dedent(f"""
        import birl
        from birl.experiments import METHODS, UNAVAILABLE, get_method, run_experiment
        assert "birl-trpo" not in METHODS and "birl-exact" in METHODS
        try:
            get_method("birl-trpo")
        except ValueError as err:
            assert "pip install 'birl[trpo]'" in str(err), err
        else:
            raise AssertionError("birl-trpo offered without torch")
        try:
            import birl.inference.solvers.trpo
        except birl.MissingExtraError as err:
            assert err.extra == "trpo" and "pip install 'birl[trpo]'" in str(err), err
        else:
            raise AssertionError("birl.inference.solvers.trpo imported without torch")
        try:
            run_experiment(settings="1", trials=1, methods="zero", out={str(tmp_path / "a")!r},
                           workers=1, progress=False)
        except birl.MissingExtraError as err:
            assert "pip install 'birl[experiments]'" in str(err) and "workers=0" in str(err)
        else:
            raise AssertionError("a sweep on Dask workers ran without dask")
        result = run_experiment(settings="1", trials=1, methods="zero",
                                out={str(tmp_path / "b")!r}, workers=0, progress=False)
        print("in-process sweep:", result.ok, len(result.results))
    """)
    result = _python(code)
    assert result.returncode == 0, result.stderr
    assert "in-process sweep: True 1" in result.stdout, result.stdout


def _block_after(heading: str) -> str:
    """The first ``python`` code block after the README heading ``heading``."""
    section = README[README.index(heading) :]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.mark.slow
def test_readme_quickstart_runs_without_extras():
    code = (
        HIDE
        + _block_after("## Quickstart")
        + textwrap.dedent("""
        loaded = [m for m in ("torch", "dask", "distributed") if sys.modules.get(m)]
        assert not loaded, loaded
        print("quickstart done")
    """)
    )
    result = _python(code)
    assert result.returncode == 0, result.stderr
    assert "quickstart done" in result.stdout


@pytest.mark.slow
def test_readme_own_simulator_section_runs_as_written():
    code = _block_after("## Your own simulator")
    code += (
        "\nreward = mcmc.get_samples()['reward'].mean(0)\nprint('argmax', int(reward.argmax()))\n"
    )
    result = _python(code)
    assert result.returncode == 0, result.stderr
    assert "argmax 15" in result.stdout, result.stdout  # the north-east corner (3, 3)


def test_model_passed_for_the_transition_names_the_mistake():
    from birl.models import ActionSpace, MonteCarloTransitionModel, Problem

    def sim(s, a, rng):
        return (s + (np.cos(a) > 0)) % 3

    model = MonteCarloTransitionModel(
        sim, 3, ActionSpace.angle(), 0.1, rng=np.random.default_rng(0)
    )
    model.add([0.0, np.pi])
    with pytest.raises(TypeError, match=r"pass `model\.problem\(\)`, not the model"):
        Problem.continuous(model, action_space=ActionSpace.angle(), means=model.means)
    with pytest.raises(TypeError, match=r"model\.problem\(\)"):
        Problem.from_tabular(model)
    assert model.problem().transition.shape == (3, 2, 3)
