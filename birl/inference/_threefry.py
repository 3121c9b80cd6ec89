"""Unrolled Threefry inside the package's compiled chain programs, on the CPU.

JAX lowers its Threefry-2x32 hash on the CPU as a rolled loop (5 iterations of 4 rounds),
to keep compilation short; everywhere else it unrolls the 20 rounds. A PolicyWalk step draws
about a dozen tiny random numbers (the key split, the state, the sign, the redraw, the
accept test, the shift move), and under XLA's CPU runtime each iteration of each of those
loops is several separately dispatched thunks: at 256 states the rolled hash costs about a
third of a ±δ step. :func:`unrolled_threefry` lowers the hash unrolled (the same arithmetic,
so the same bits: the draws do not change) for the programs compiled in its scope, at the
price of 0.5–2 s more compilation of a chain (``benchmarks/policywalk.py`` reports both
lowerings' step rates and compile times).

The rule is switched per thread, by a flag read when JAX lowers a program, so programs
compiled elsewhere (the user's own, other threads) keep JAX's default. It uses JAX's private
lowering registry; where that is not there (another JAX version), the scope does nothing.
"""

from __future__ import annotations

import contextlib
import threading

__all__ = ["unrolled_threefry"]

_LOCAL = threading.local()


def _install() -> bool:
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32 as tf

        primitive = tf.threefry2x32_p
        rolled = tf._threefry2x32_cpu_lowering_rule
        unrolled = tf._threefry2x32_lowering_rule
    except (ImportError, AttributeError):
        return False

    def rule(ctx, *args, **params):
        chosen = unrolled if getattr(_LOCAL, "depth", 0) else rolled
        return chosen(ctx, *args, **params)

    mlir.register_lowering(primitive, rule, platform="cpu")
    return True


_INSTALLED = _install()


@contextlib.contextmanager
def unrolled_threefry():
    """Programs that JAX lowers in this scope (this thread) hash random bits unrolled."""
    _LOCAL.depth = getattr(_LOCAL, "depth", 0) + 1
    try:
        yield _INSTALLED
    finally:
        _LOCAL.depth -= 1
