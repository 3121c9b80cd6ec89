"""Unrolled Threefry inside the package's compiled chain programs, on the CPU.

JAX lowers its Threefry-2x32 hash on the CPU as a rolled loop (5 iterations of 4 rounds),
to keep compilation short; everywhere else it unrolls the 20 rounds. A PolicyWalk step draws
about a dozen tiny random numbers (the key split, the state, the sign, the redraw, the
accept test, the shift move), and under XLA's CPU runtime each iteration of each rolled loop
is several separately dispatched thunks: when a step made one hash call per number, the
rolled hash cost about a third of a ±δ step at 256 states. :func:`unrolled_threefry` lowers
the hash unrolled (the same arithmetic, so the same bits) for the programs compiled in its
scope (``benchmarks/policywalk.py`` reports both lowerings' step rates and compile times).

The rule is switched per thread, by a flag read when JAX lowers a program, so programs
compiled elsewhere (the user's own, other threads) keep JAX's default. It uses JAX's private
lowering registry; where that is not there (another JAX version), the scope does nothing.

The step draws all its numbers from **one** hash call: :func:`step_words` takes a vector of
32-bit words from ``jax.random.bits`` (one Threefry call over a counter vector, as
``jax.random.split`` is), and :func:`uniform_from`, :func:`coin_from`, :func:`randint_from`,
:func:`normal_from` and :func:`key_from` turn words into the step's numbers and the solver's
key. Unrolled, each separate ``jax.random`` call is a hundred-odd instructions of the chain
program; one vector call keeps the program (and its compilation) small.
"""

from __future__ import annotations

import contextlib
import math
import threading

import jax
import jax.numpy as jnp
from jax import lax

__all__ = [
    "coin_from",
    "key_from",
    "key_words",
    "normal_from",
    "randint_from",
    "step_words",
    "uniform_from",
    "unrolled_threefry",
]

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


# --------------------------------------------------------------------------- one hash a step
def key_words(rng_key) -> int:
    """How many uint32 words make up a key like ``rng_key`` (2 for Threefry)."""
    if jnp.issubdtype(jnp.asarray(rng_key).dtype, jax.dtypes.prng_key):
        return math.prod(jax.random.key_data(rng_key).shape)
    return math.prod(jnp.shape(rng_key))


def step_words(rng_key, num_words: int):
    """``num_words`` random uint32 words from one hash call (``jax.random.bits``)."""
    return jax.random.bits(rng_key, (num_words,), jnp.uint32)


def key_from(words, like):
    """A key of the same kind as ``like`` whose data are ``words`` (as ``split`` makes
    keys: the hash's output words are the new key's data)."""
    if jnp.issubdtype(jnp.asarray(like).dtype, jax.dtypes.prng_key):
        shape = jax.random.key_data(like).shape
        return jax.random.wrap_key_data(words.reshape(shape), impl=jax.random.key_impl(like))
    return words.reshape(jnp.shape(like)).astype(jnp.asarray(like).dtype)


def uniform_from(words, dtype):
    """A uniform draw on ``[0, 1)`` from two words, converted as ``jax.random.uniform``
    converts bits: the mantissa of a float in ``[1, 2)``, minus 1 (23 bits of the first word
    for float32; 52 bits of both for float64)."""
    dtype = jnp.dtype(dtype)
    if dtype.itemsize == 8:
        bits = (words[0].astype(jnp.uint64) << 32) | words[1].astype(jnp.uint64)
        mantissa = (bits >> 12) | jnp.uint64(0x3FF0000000000000)
        return lax.bitcast_convert_type(mantissa, jnp.float64) - 1.0
    mantissa = (words[0] >> 9) | jnp.uint32(0x3F800000)
    return (lax.bitcast_convert_type(mantissa, jnp.float32) - 1.0).astype(dtype)


def coin_from(word):
    """A fair coin (``True`` with probability ½): the top bit of ``word``."""
    return (word >> 31) == 1


def randint_from(words, n: int):
    """A uniform integer in ``[0, n)`` from two words: ``(w₀·2³² + w₁) mod n``, exact in
    uint32 arithmetic for ``n ≤ 2¹⁶`` (bias ``≤ n/2⁶⁴``); above that ``w₁ mod n`` (bias
    ``≤ n/2³²``)."""
    n = int(n)
    if n < 1:
        raise ValueError(f"randint_from needs n >= 1; got {n}")
    m = jnp.uint32(n)
    if n <= 2**16:
        hi = ((words[0] % m) * jnp.uint32(2**32 % n)) % m
        return ((hi + words[1] % m) % m).astype(jnp.int32)
    return (words[1] % m).astype(jnp.int32)


def normal_from(words, dtype):
    """A standard normal draw from two words: ``√2·erfinv(2u − 1)`` (as
    ``jax.random.normal``), ``u`` by :func:`uniform_from`, kept off −1."""
    x = 2.0 * uniform_from(words, dtype) - 1.0
    x = jnp.maximum(x, jnp.nextafter(jnp.asarray(-1.0, x.dtype), jnp.asarray(0.0, x.dtype)))
    return jnp.sqrt(jnp.asarray(2.0, x.dtype)) * lax.erf_inv(x)
