"""birl — Bayesian inverse reinforcement learning with continuous action spaces.

The core (models, the exact solver, PolicyWalk, reports) needs no optional extra; three parts do:

* the TRPO solver needs ``torch``: ``pip install 'birl[trpo]'``;
* sweeps on Dask (``birl experiment`` with workers) need ``dask`` and ``distributed``:
  ``pip install 'birl[experiments]'``;
* the SUMO simulation of the I-80 (``birl simulate-i80``) needs ``eclipse-sumo``:
  ``pip install 'birl[sumo]'``.

``pip install 'birl[all]'`` installs all three. Asking for one of these parts without its
extra raises :class:`MissingExtraError`, which names the command that installs it.
"""

from __future__ import annotations

import importlib.util

from birl.compilation_cache import enable_compilation_cache
from birl.xla_threads import set_xla_cpu_threads, xla_cpu_threads

__version__ = "0.1.0"

__all__ = [
    "MissingExtraError",
    "__version__",
    "enable_compilation_cache",
    "has_module",
    "require_extra",
    "set_xla_cpu_threads",
    "xla_cpu_threads",
]


class MissingExtraError(ImportError):
    """A part of birl needs an optional dependency that is not installed.

    The message names the extra that installs it, e.g. ``pip install 'birl[trpo]'``.
    """

    exit_status = 2  # the ``birl`` command line: an installation problem, one line, exit 2

    def __init__(self, what: str, modules: tuple[str, ...], extra: str, hint: str = ""):
        names = " and ".join(modules)
        verb = "is" if len(modules) == 1 else "are"
        message = f"{what} needs {names}, which {verb} not installed: pip install 'birl[{extra}]'"
        super().__init__(f"{message}; {hint}" if hint else message)
        self.extra = extra
        self.modules = tuple(modules)


def has_module(name: str) -> bool:
    """Whether the top-level module ``name`` can be imported (without importing it)."""
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):  # a broken or half-installed package
        return False


def require_extra(what: str, modules: tuple[str, ...], extra: str, hint: str = "") -> None:
    """Raise :class:`MissingExtraError` unless every module of ``modules`` can be imported.

    ``what`` names the part that needs them, ``extra`` the extra that installs them, ``hint``
    (optional) another way out, appended to the message.

    >>> require_extra("the standard library", ("json",), "none")
    >>> require_extra("the warp drive", ("no_such_module_xyz",), "warp")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    birl.MissingExtraError: the warp drive needs no_such_module_xyz, which is not installed: \
pip install 'birl[warp]'
    """
    missing = [m for m in modules if not has_module(m)]
    if missing:
        raise MissingExtraError(what, tuple(missing), extra, hint)
