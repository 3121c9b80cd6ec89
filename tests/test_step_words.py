"""One hash call per PolicyWalk step: the word-to-number conversions of
``birl.inference._threefry`` (golden values and distribution checks) and the count of
Threefry calls in a compiled step."""

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
import pytest
from scipy import stats

from birl.inference import ExactSolver, build_policywalk
from birl.inference._threefry import (
    coin_from,
    key_from,
    key_words,
    normal_from,
    randint_from,
    step_words,
    uniform_from,
)
from birl.models import Demonstrations, Problem, birl_model

U32 = jnp.uint32


def _words(*w):
    return jnp.asarray(w, dtype=U32)


def test_uniform_golden_values():
    # The mantissa of 1.m minus 1: word 0 -> 0, all ones -> 1 - 2^-23, top bit alone -> 1/2.
    assert float(uniform_from(_words(0, 0), jnp.float32)) == 0.0
    assert float(uniform_from(_words(0xFFFFFFFF, 0), jnp.float32)) == 1.0 - 2.0**-23
    assert float(uniform_from(_words(0x80000000, 7), jnp.float32)) == 0.5
    # Only the top 23 bits of the first word count in float32.
    assert float(uniform_from(_words(0x000001FF, 0xFFFFFFFF), jnp.float32)) == 0.0


def test_uniform_float64_uses_52_bits_of_both_words():
    with jax.enable_x64(True):
        u = uniform_from(_words(0x80000000, 0x00001000), jnp.float64)
        assert u.dtype == jnp.float64
        assert float(u) == 0.5 + 2.0**-52


def test_coin_is_the_top_bit():
    assert bool(coin_from(U32(0x80000000)))
    assert not bool(coin_from(U32(0x7FFFFFFF)))


@pytest.mark.parametrize("n", [1, 5, 256, 625, 65536, 100_003])
def test_randint_is_the_64_bit_value_mod_n(n):
    rng = np.random.default_rng(n)
    hi, lo = rng.integers(0, 2**32, size=(2, 200), dtype=np.uint64)
    got = np.asarray(jax.vmap(lambda a, b: randint_from(jnp.stack([a, b]), n))(
        jnp.asarray(hi, U32), jnp.asarray(lo, U32)
    ))  # fmt: skip
    if n <= 2**16:
        want = [(int(h) * 2**32 + int(lo_)) % n for h, lo_ in zip(hi, lo, strict=True)]
    else:  # documented fallback: the low word mod n
        want = [int(lo_) % n for lo_ in lo]
    np.testing.assert_array_equal(got, want)
    assert got.dtype == np.int32 and got.min() >= 0 and got.max() < n


def test_randint_rejects_an_empty_range():
    with pytest.raises(ValueError, match="n >= 1"):
        randint_from(_words(1, 2), 0)


def test_draws_from_hashed_words_have_the_right_distributions():
    # 20,000 draws from fixed keys (deterministic). Under the null each p-value is uniform,
    # so p > 1e-3 fails a correct implementation with probability 1e-3 per check; a wrong
    # conversion (a bias of a few percent) gives p far below that at this size.
    words = step_words(jax.random.key(0), 4 * 20_000).reshape(20_000, 4)
    u = np.asarray(jax.vmap(lambda w: uniform_from(w[:2], jnp.float32))(words))
    z = np.asarray(jax.vmap(lambda w: normal_from(w[2:], jnp.float32))(words))
    k = np.asarray(jax.vmap(lambda w: randint_from(w[1:3], 5))(words))
    c = np.asarray(jax.vmap(lambda w: coin_from(w[3]))(words))
    assert stats.kstest(u, "uniform").pvalue > 1e-3
    assert stats.kstest(z, "norm").pvalue > 1e-3
    assert np.isfinite(z).all()
    assert stats.chisquare(np.bincount(k, minlength=5)).pvalue > 1e-3
    assert stats.binomtest(int(c.sum()), c.size).pvalue > 1e-3


def test_key_from_keeps_the_key_kind():
    typed = jax.random.key(1)
    words = step_words(typed, 2)
    k = key_from(words, typed)
    assert jax.dtypes.issubdtype(k.dtype, jax.dtypes.prng_key)
    np.testing.assert_array_equal(np.asarray(jax.random.key_data(k)), np.asarray(words))
    raw = jax.random.PRNGKey(1)
    assert key_words(raw) == key_words(typed) == 2
    assert key_from(words, raw).dtype == raw.dtype


HASHES = {"random_bits", "random_split", "random_fold_in", "threefry2x32"}


def _count_threefry(jaxpr) -> int:
    """Hash calls in a jaxpr (typed keys' ``random_bits``/``random_split``/``random_fold_in``
    or raw ``threefry2x32``), its sub-jaxprs (loops, conditionals, calls) included."""
    n = 0
    for eqn in jaxpr.eqns:
        n += eqn.primitive.name in HASHES
        for p in eqn.params.values():
            for sub in p if isinstance(p, list | tuple) else (p,):
                if hasattr(sub, "eqns"):  # a Jaxpr
                    n += _count_threefry(sub)
                elif hasattr(getattr(sub, "jaxpr", None), "eqns"):  # a ClosedJaxpr
                    n += _count_threefry(sub.jaxpr)
    return n


def test_a_policywalk_step_hashes_once():
    # Every number of the step (state, sign, redraw, accept, shift, alpha, the solver's key)
    # comes from one vector of words; before, a step made about a dozen hash calls.
    t = np.zeros((3, 2, 3))
    t[:, 0, 0] = t[:, 1, 2] = 1.0
    problem = Problem.from_tabular(t, gamma=0.9)
    demos = Demonstrations(states=np.array([0, 1, 2]), actions=np.array([1, 1, 0]))
    init_fn, step_fn = build_policywalk(
        birl_model,
        (problem, demos),
        {"alpha": dist.LogNormal(0.0, 1.0)},
        solver=ExactSolver(),
        step_size=0.25,
    )
    state = init_fn(jax.random.key(0), num_warmup=10)
    jaxpr = jax.make_jaxpr(step_fn)(jax.random.key(1), state)
    assert _count_threefry(jaxpr.jaxpr) == 1
