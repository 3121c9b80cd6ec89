"""The notebooks under ``notebooks/``: stored without outputs, and runnable top to bottom.

The fast tests read every notebook and check that it is stored clean (no outputs, no execution
counts) and that its first code cell is the parameter cell reading ``BIRL_NOTEBOOK_QUICK``.
The slow test executes each notebook as a user or CI does, with ``jupyter nbconvert
--to notebook --execute --output-dir DIR`` at its tiny sizes (``BIRL_NOTEBOOK_QUICK=1``):
nbconvert fails on the first cell that raises; the executed copy goes to a temporary folder,
the tracked notebook is left unchanged (checked byte for byte and with ``git diff``), and no
cell prints a warning of tqdm's (``TqdmWarning: IProgress not found``: the dev extra
installs ``ipywidgets``).

The kernel is the interpreter running the tests: the test writes a kernel spec named
``birl-tests`` whose ``argv`` starts with ``sys.executable`` into a temporary directory, puts
that directory first on ``JUPYTER_PATH`` and asks nbconvert for that kernel
(``--ExecutePreprocessor.kernel_name``), so ``.venv/bin/python -m pytest
tests/test_notebooks.py -m slow`` runs the notebooks with the virtualenv's ``birl`` and
``ipykernel``, whatever other kernels are installed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
EXPECTED = ("01_quickstart.ipynb", "02_objectworld.ipynb", "03_highway.ipynb")
CELL_TIMEOUT_S = 300
QUICK_VARIABLE = "BIRL_NOTEBOOK_QUICK"
KERNEL = "birl-tests"


def _read(path: Path):
    return nbformat.read(path, as_version=4)


def _code_cells(nb) -> list:
    return [c for c in nb.cells if c.cell_type == "code"]


def test_every_notebook_is_present():
    assert tuple(p.name for p in NOTEBOOKS) == EXPECTED


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_is_stored_without_outputs(path):
    nb = _read(path)
    nbformat.validate(nb)
    dirty = [
        i
        for i, cell in enumerate(nb.cells)
        if cell.cell_type == "code" and (cell.outputs or cell.execution_count is not None)
    ]
    assert not dirty, f"{path.name}: cells {dirty} hold outputs or execution counts"
    assert nb.metadata["kernelspec"]["name"] == "python3"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_starts_with_its_parameter_cell(path):
    first = _code_cells(_read(path))[0].source
    assert f'os.environ.get("{QUICK_VARIABLE}", "0") == "1"' in first
    assert "QUICK" in first and "SEED" in first


def _venv_kernel(root: Path) -> Path:
    """A ``birl-tests`` kernel spec running this interpreter, under ``root`` (a JUPYTER_PATH)."""
    spec = root / "kernels" / KERNEL
    spec.mkdir(parents=True)
    argv = [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"]
    kernel = {"argv": argv, "display_name": "birl tests", "language": "python"}
    (spec / "kernel.json").write_text(json.dumps(kernel))
    return root


def _tracked_unchanged(path: Path) -> bool:
    """``git diff --quiet`` on ``path`` (True where git or the repository is missing)."""
    try:
        done = subprocess.run(
            ["git", "diff", "--quiet", "--", str(path)], cwd=NOTEBOOK_DIR, timeout=60
        )
    except (OSError, subprocess.TimeoutExpired):
        return True
    return done.returncode != 1


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_quickly_top_to_bottom(path, tmp_path):
    pytest.importorskip("nbconvert")
    pytest.importorskip("ipykernel")
    before = path.read_bytes()
    env = dict(
        os.environ,
        JUPYTER_PATH=str(_venv_kernel(tmp_path / "jupyter")),
        JAX_PLATFORMS="cpu",
        **{QUICK_VARIABLE: "1"},
    )
    out = tmp_path / "executed"
    argv = [
        sys.executable, "-m", "jupyter", "nbconvert", "--to", "notebook", "--execute",
        f"--ExecutePreprocessor.kernel_name={KERNEL}",
        f"--ExecutePreprocessor.timeout={CELL_TIMEOUT_S}",
        "--ExecutePreprocessor.startup_timeout=120",
        "--output-dir", str(out), str(path),
    ]  # fmt: skip
    start = time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True, cwd=tmp_path, env=env)
    wall = time.perf_counter() - start
    assert done.returncode == 0, done.stderr[-4000:]  # the failing cell and its traceback
    assert path.read_bytes() == before, f"nbconvert modified {path}"
    assert _tracked_unchanged(path), f"git diff: {path} changed"
    nb = _read(out / path.name)
    outputs = [o for c in _code_cells(nb) for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    for warning in ("TqdmWarning", "IProgress not found"):
        assert warning not in text, f"{path.name} prints {warning!r}"
    print(f"{path.name}: {wall:.1f} s")
