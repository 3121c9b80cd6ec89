"""A persistent cache of compiled XLA programs, so a new Python process does not recompile.

Inside one process a chain of a given shape compiles once (:mod:`birl.inference.policywalk_loop`);
a new process (a notebook restart, each ``birl`` command) compiles again: about 6 s for a
256-state PolicyWalk chain on one core, most of it XLA's code generation.
:func:`enable_compilation_cache` turns on JAX's persistent compilation cache, so the programs
compiled once are read back from disk in later processes.

It sets process-wide JAX options, so the package never calls it on its own: call it at the
top of a notebook or script, or set ``BIRL_COMPILATION_CACHE`` to a directory for the
``birl`` command line.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["default_cache_dir", "enable_compilation_cache"]


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/birl/jax`` (``~/.cache/birl/jax`` when the variable is unset)."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "birl" / "jax"


def enable_compilation_cache(directory=None, *, min_compile_seconds: float = 0.2) -> Path:
    """Keep compiled programs in ``directory`` (default :func:`default_cache_dir`).

    Programs that took at least ``min_compile_seconds`` to compile are written; a later
    process that compiles the same program (same shapes, options, JAX version and machine)
    loads it instead. Returns the directory.

    >>> import birl
    >>> birl.enable_compilation_cache()  # doctest: +SKIP
    PosixPath('/home/me/.cache/birl/jax')

    (Not run by the doctests: it changes JAX's options for the whole process;
    ``tests/test_compile.py`` checks that a second process reads the cache.)
    """
    import jax

    if not (isinstance(min_compile_seconds, int | float) and min_compile_seconds >= 0):
        raise ValueError(f"min_compile_seconds must be a number >= 0; got {min_compile_seconds!r}")
    path = Path(default_cache_dir() if directory is None else directory).expanduser()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OSError(f"cannot create the compilation cache directory {path}: {e}") from e
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_seconds))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
