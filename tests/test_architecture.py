"""The package's layering, read from the source: who may import whom, where torch lives.

Every ``import`` statement of every module is read with :mod:`ast` (function-level imports
included, since a lazy import is still a dependency), so a new module that breaks a rule
fails here with the module, the line and the import named.

* ``birl.models`` imports no other birl package (the maths stands alone);
* ``birl.domains`` imports only ``birl.models`` (domains hold data and simulators);
* ``birl.inference`` imports no ``domains``, ``reports`` or ``experiments``;
* ``birl.reports`` imports no ``experiments`` and no ``domains``;
* torch is imported only by the TRPO optimiser module;
* no module is longer than 600 lines.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "birl"

#: package -> the birl packages it may import (besides itself and the top-level ``birl``)
ALLOWED = {
    "models": set(),
    "domains": {"models"},
    "inference": {"models"},
    "reports": {"models", "inference"},
}
TORCH_MODULES = {"birl.inference.solvers.trpo_optim"}
MAX_LINES = 600


def _modules():
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        yield ".".join(rel.parts).removesuffix(".__init__"), path


def _imports(path: Path):
    """``(line, imported module)`` of every absolute import in ``path``."""
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module
            if node.module == "birl":  # ``from birl import models``
                for alias in node.names:
                    yield node.lineno, f"birl.{alias.name}"


def _package(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[0] == "birl" else None


def test_layers_import_only_the_layers_below_them():
    broken = []
    for module, path in _modules():
        own = _package(module)
        if own not in ALLOWED:
            continue
        for line, imported in _imports(path):
            target = _package(imported)
            if target is None or target == own or not (ROOT / target).is_dir():
                continue
            if target not in ALLOWED[own]:
                broken.append(f"{path.relative_to(ROOT.parent)}:{line} imports {imported}")
    assert not broken, "layering rules broken:\n" + "\n".join(broken)


def test_torch_is_imported_only_by_the_trpo_optimiser():
    found = [
        f"{path.relative_to(ROOT.parent)}:{line}"
        for module, path in _modules()
        for line, imported in _imports(path)
        if imported.split(".")[0] == "torch" and module not in TORCH_MODULES
    ]
    assert not found, (
        "torch imported outside " + ", ".join(sorted(TORCH_MODULES)) + ":\n" + ("\n".join(found))
    )


def test_no_module_is_longer_than_600_lines():
    long = {
        str(path.relative_to(ROOT.parent)): n
        for _, path in _modules()
        if (n := len(path.read_text().splitlines())) > MAX_LINES
    }
    assert not long, f"modules over {MAX_LINES} lines: {long}"


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_every_package_has_a_module_docstring(package):
    doc = ast.get_docstring(ast.parse((ROOT / package / "__init__.py").read_text()))
    assert doc, f"birl/{package}/__init__.py has no docstring saying what the package holds"
