"""PolicyWalk throughput: what a user's ``MCMC.run`` gives, and the compiled step alone.

For each problem, one chain (``JAX_PLATFORMS=cpu``; Eigen's intra-op kernels on one thread,
``--xla_cpu_multi_thread_eigen=false``; XLA's runtime pool keeps its default size, one thread
per CPU, unless ``--one-thread`` or ``--one-core`` is given):

* **end to end**: ``MCMC(PolicyWalk(...), progress_bar=False).run`` of ``--proposals``
  iterations, a first one (compilation included; the XLA compile seconds are printed) and
  a second one on a new ``MCMC`` object with another key and another length (it should
  compile nothing but numpyro's reshaping of the samples); and the **first-call wait**, the
  seconds a first run (its programs forgotten) takes beyond the second run's rate, with the
  chain's loop compiled on a second thread beside the init program
  (:mod:`birl.inference._compile_ahead`, the default) and after it;
* **compiled**: the kernel step alone, ``lax.scan`` over a block of proposals compiled
  once, then timed on two fresh blocks (the faster counts): the default kernel (half the
  proposals redraw a coordinate uniformly over the box, plus the shift move) and the ±δ
  walk alone
  (``redraw_prob=0, shift_move=False``), whose proposals are local and rarely re-solve;
  the default kernel twice: with the Threefry hash unrolled, as ``MCMC.run`` compiles it
  (:mod:`birl.inference._threefry`), and with JAX's default rolled CPU lowering (same
  draws), with each one's compile seconds;
* **ValueWalk-style reference**: PolicyWalk as Ramachandran & Amir and the ValueWalk
  paper's ``PolicyWalkRamachandran`` run it, written here in NumPy: the optimal policy is
  cached; each proposal evaluates it for the proposed reward (a linear solve) and only
  when some action beats it is the MDP re-solved, by value iteration warm-started from
  that evaluation;
* **naive reference**: value iteration from scratch at every proposal.

Ratios are against the references, all run in this process. Targets (issue 14): first-call
compile ≤ 3 s at 256 states and none on the second call; compiled step ≥ 50,000
proposals/s at Levine n = 16 (256 states) and ≥ 10,000/s on the 625-state, K = 32 problem.

Run: ``python benchmarks/policywalk.py [--proposals N] [--reference-proposals N]
[--one-core | --one-thread]``. ``--one-core`` pins the process to one CPU before JAX starts, so
that XLA's thread pool has one thread: "one core" as the targets state it. On this 2-core
machine the compiled step was then 1.2–1.6× faster at 256 states and compilation 1.3–1.8×
slower (:mod:`birl.experiments.affinity`). ``--one-thread`` gives the pool one thread without
pinning (:func:`birl.set_xla_cpu_threads`): the step as fast (1.24–1.32× the default at 256
states), compilation unchanged.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# One thread everywhere: one chain on one core, NumPy's references included.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
# One intra-op thread: XLA's multi-threaded CPU kernels slow these small operations down.
os.environ.setdefault(
    "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
)
if "--one-core" in sys.argv[1:]:
    from birl.experiments.affinity import pin_to_core

    # Before JAX starts: XLA sizes its thread pool from the CPUs this process may use.
    pin_to_core(0)
if "--one-thread" in sys.argv[1:]:
    from birl.xla_threads import set_xla_cpu_threads

    set_xla_cpu_threads(1)  # before JAX starts: one pool thread, the CPUs left as they are

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from numpyro.infer import MCMC  # noqa: E402

from birl.domains import objectworld  # noqa: E402
from birl.inference import ExactSolver, PolicyWalk, _compile_ahead, policywalk_loop  # noqa: E402
from birl.inference._threefry import unrolled_threefry  # noqa: E402
from birl.models import birl_model  # noqa: E402

BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"


def end_to_end_rate(problem, demos, *, step, num, key=0, **model_kwargs):
    """Proposals/s of ``MCMC.run`` (one chain, no warm-up) and the XLA compile seconds."""
    compiled = []

    def listen(event, duration, **kwargs):
        if event == BACKEND_COMPILE:
            compiled.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        kernel = PolicyWalk(birl_model, solver=ExactSolver(), step_size=step)
        mcmc = MCMC(kernel, num_warmup=0, num_samples=num, progress_bar=False)
        t0 = time.perf_counter()
        mcmc.run(jax.random.key(key), problem, demos, **model_kwargs)
        jax.block_until_ready(mcmc.get_samples())
        dt = time.perf_counter() - t0
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    return num / dt, sum(compiled), len(compiled)


def first_call_overhead(problem, demos, *, step, num, rate, ahead, **model_kwargs):
    """Seconds a first ``MCMC.run`` of ``num`` proposals takes beyond ``num / rate`` (the
    compiled chain's time): its programs forgotten first, the chain's loop compiled beside
    the init program (``ahead``) or after it."""
    policywalk_loop.clear_compiled()
    _compile_ahead.ENABLED = ahead
    try:
        first, _, _ = end_to_end_rate(problem, demos, step=step, num=num, key=2, **model_kwargs)
    finally:
        _compile_ahead.ENABLED = True
    return num / first - num / rate


def compiled_rate(problem, demos, *, step, num, key=0, local=False, unrolled=True, **model_kwargs):
    """Proposals/s of the compiled PolicyWalk step (one chain), compile excluded: the best
    of two timed blocks of ``num // 2`` proposals (``local``: the ±δ walk alone, no redraw
    or shift move; ``unrolled``: the Threefry hash unrolled, as ``MCMC.run`` compiles it,
    else JAX's default rolled CPU lowering). Returns the rate, the share of proposals that
    called the solver and the compile seconds."""
    moves = dict(redraw_prob=0.0, shift_move=False) if local else {}
    kernel = PolicyWalk(birl_model, solver=ExactSolver(), step_size=step, **moves)
    args, kwargs = (problem, demos), model_kwargs
    state = kernel.init(jax.random.key(key), 0, None, args, kwargs)

    def block(state):
        def body(st, _):
            st = kernel.sample(st, args, kwargs)
            return st, st.solver_called

        return jax.lax.scan(body, state, None, length=num // 2)

    t0 = time.perf_counter()
    with unrolled_threefry() if unrolled else contextlib.nullcontext():
        block = jax.jit(block).lower(state).compile()
    compile_s = time.perf_counter() - t0
    state, _ = jax.block_until_ready(block(state))  # burn-in block
    times, called = [], []
    for _ in range(2):
        t0 = time.perf_counter()
        state, c = jax.block_until_ready(block(state))
        times.append(time.perf_counter() - t0)
        called.append(np.asarray(c))
    return (num // 2) / min(times), float(np.mean(called)), compile_s


def naive_rate(problem, demos, *, step, num, r_max, alpha, seed=0, tol=1e-6):
    """Proposals/s of a PolicyWalk that re-solves by NumPy value iteration every proposal."""
    t = np.asarray(problem.transition, dtype=np.float64)
    g = problem.gamma
    s_idx, a = demos.pairs()
    emission = None
    if problem.is_continuous:
        emission = np.asarray(demos.log_emission(problem), dtype=np.float64)
    rng = np.random.default_rng(seed)
    n = problem.num_states
    reward = _lattice_start(rng, n, step, r_max)

    def log_post(r):
        v = np.zeros(n)
        while True:  # value iteration from scratch
            q = r[:, None] + g * (t @ v)
            v_new = q.max(1)
            if np.max(np.abs(v_new - v)) < tol:
                break
            v = v_new
        return _log_likelihood_np(q, s_idx, a, alpha, emission)

    lp = log_post(reward)
    t0 = time.perf_counter()
    for _ in range(num):
        j = rng.integers(n)
        new = reward.copy()
        new[j] += step * rng.choice([-1, 1])
        if abs(new[j]) > r_max + 1e-9:
            continue
        lp_new = log_post(new)
        if np.log(rng.uniform()) < lp_new - lp:
            reward, lp = new, lp_new
    return num / (time.perf_counter() - t0)


def _lattice_start(rng, n, step, r_max):
    """A uniform lattice point of the box, as PolicyWalk starts its chains."""
    k = int(round(r_max / step))
    return step * rng.integers(-k, k + 1, n).astype(float)


def _log_likelihood_np(q, s_idx, a, alpha, emission):
    logits = alpha * q[s_idx]
    logits -= logits.max(1, keepdims=True)
    logp = logits - np.log(np.exp(logits).sum(1, keepdims=True))
    if emission is not None:
        m = logp + emission
        mx = m.max(1, keepdims=True)
        return float(np.sum(mx[:, 0] + np.log(np.exp(m - mx).sum(1))))
    return float(np.sum(logp[np.arange(len(a)), a]))


def valuewalk_rate(problem, demos, *, step, num, r_max, alpha, seed=0, tol=1e-6):
    """Proposals/s of PolicyWalk with a cached policy, as the ValueWalk paper runs it.

    Each proposal evaluates the cached policy ``π`` for the proposed reward
    (``V = (I − γ T_π)⁻¹ R̃`` by a linear solve, ``Q = R̃ + γ T V``); if some action beats
    ``π`` the MDP is re-solved by value iteration warm-started from ``V``. Returns
    ``(proposals/s, share of proposals that re-solved)``.
    """
    t = np.asarray(problem.transition, dtype=np.float64)
    g, n = problem.gamma, problem.num_states
    s_idx, a = demos.pairs()
    emission = None
    if problem.is_continuous:
        emission = np.asarray(demos.log_emission(problem), dtype=np.float64)
    rng = np.random.default_rng(seed)
    rows = np.arange(n)
    eye = np.eye(n)
    reward = _lattice_start(rng, n, step, r_max)

    def evaluate(r, pol):
        v = np.linalg.solve(eye - g * t[rows, pol], r)
        return r[:, None] + g * (t @ v), v

    def solve(r, v):
        while True:  # value iteration, warm-started
            q = r[:, None] + g * (t @ v)
            v_new = q.max(1)
            if np.max(np.abs(v_new - v)) < tol:
                return q.argmax(1)
            v = v_new

    policy = solve(reward, np.zeros(n))
    q, _ = evaluate(reward, policy)
    lp = _log_likelihood_np(q, s_idx, a, alpha, emission)
    resolved = 0
    t0 = time.perf_counter()
    for _ in range(num):
        j = rng.integers(n)
        new = reward.copy()
        new[j] += step * rng.choice([-1, 1])
        if abs(new[j]) > r_max + 1e-9:
            continue
        q_new, v = evaluate(new, policy)
        new_policy = policy
        if np.any(q_new.max(1) > q_new[rows, policy] + 1e-9):
            resolved += 1
            new_policy = solve(new, v)
            q_new, _ = evaluate(new, new_policy)
        lp_new = _log_likelihood_np(q_new, s_idx, a, alpha, emission)
        if np.log(rng.uniform()) < lp_new - lp:
            reward, lp, policy = new, lp_new, new_policy
    return num / (time.perf_counter() - t0), resolved / num


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--proposals", type=int, default=20_000)
    ap.add_argument("--reference-proposals", type=int, default=400)
    ap.add_argument("--naive-proposals", type=int, default=100)
    ap.add_argument(
        "--one-core",
        action="store_true",
        help="pin the process to one CPU before JAX starts (XLA's thread pool then has one "
        "thread: the step runs faster, compilation more slowly)",
    )
    ap.add_argument(
        "--one-thread",
        action="store_true",
        help="one thread in XLA's CPU pool (birl.set_xla_cpu_threads(1)), the CPUs left as "
        "they are: the step as fast as pinned, compilation as fast as unpinned",
    )
    args = ap.parse_args()
    rows = []
    cases = []
    for n in (10, 16):
        w = objectworld.levine(n=n, determinism=0.7, seed=0)
        demos = w.demonstrations(jax.random.key(1), num_trajectories=16, length=8)
        # Levine's reward is +5 / −10: the prior box must hold it.
        cases.append((f"Levine n={n} (S={n * n}, A=5)", w.problem, demos, 0.5, 10.0))
    w = objectworld.thesis(n=25, num_colour1=8, num_colour2=8, num_candidates=32, seed=0)
    demos = w.demonstrations(jax.random.key(1), num_trajectories=50, length=4)
    cases.append(("thesis 25×25 (S=625, K=32)", w.problem, demos, 0.05, 1.0))
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "?"
    dtype = jnp.zeros(1).dtype
    from birl.xla_threads import xla_cpu_threads

    print(
        f"jax {jax.__version__}, devices {jax.devices()}, float {dtype}, CPUs {cpus}, "
        f"XLA CPU pool threads {xla_cpu_threads()}"
    )
    for name, problem, demos, step, r_max in cases:
        kw = dict(r_max=r_max, alpha=5.0)
        first, compile_s, n_first = end_to_end_rate(
            problem, demos, step=step, num=args.proposals, key=0, **kw
        )
        second, compile_2, n_second = end_to_end_rate(
            problem, demos, step=step, num=args.proposals // 2 + 7, key=1, **kw
        )
        over = {
            ahead: first_call_overhead(
                problem, demos, step=step, num=args.proposals, rate=second, ahead=ahead, **kw
            )
            for ahead in (False, True)
        }
        fast, stale, c_fast = compiled_rate(problem, demos, step=step, num=args.proposals, **kw)
        rolled, _, c_rolled = compiled_rate(
            problem, demos, step=step, num=args.proposals, unrolled=False, **kw
        )
        local, stale_local, _ = compiled_rate(
            problem, demos, step=step, num=args.proposals, local=True, **kw
        )
        vw, resolved = valuewalk_rate(problem, demos, step=step, num=args.reference_proposals, **kw)
        slow = naive_rate(problem, demos, step=step, num=args.naive_proposals, **kw)
        rows.append(
            dict(
                name=name,
                first=first,
                second=second,
                compile_s=compile_s,
                compiles_second=n_second,
                overhead=over[True],
                overhead_serial=over[False],
                compiled=fast,
                compiled_rolled=rolled,
                compiled_local=local,
                valuewalk=vw,
                naive=slow,
                stale=stale,
            )
        )
        print(
            f"{name}\n"
            f"  MCMC.run, first  {first:10,.0f} prop/s  ({n_first} XLA compiles, "
            f"{compile_s:.2f} s)   x{first / vw:,.1f} ValueWalk-style\n"
            f"  MCMC.run, second {second:10,.0f} prop/s  ({n_second} XLA compiles, "
            f"{compile_2:.2f} s)   x{second / vw:,.1f} ValueWalk-style\n"
            f"  first-call wait  {over[True]:10.2f} s       (a first run's wall beyond the "
            f"second's rate; {over[False]:.2f} s with the loop compiled after init)\n"
            f"  compiled step    {fast:10,.0f} prop/s  (stale {stale:.2f})"
            f"   x{fast / vw:,.1f} ValueWalk-style, x{fast / slow:,.0f} naive\n"
            f"  compiled, rolled {rolled:10,.0f} prop/s  (JAX's default CPU hash; unrolled"
            f" x{fast / rolled:.2f}, compile {c_fast:.1f} s vs {c_rolled:.1f} s)\n"
            f"  compiled, ±δ only{local:10,.0f} prop/s  (stale {stale_local:.2f})\n"
            f"  ValueWalk-style  {vw:10,.1f} prop/s  (re-solved {resolved:.2f})\n"
            f"  naive NumPy VI   {slow:10,.1f} prop/s",
            flush=True,
        )
    return rows


if __name__ == "__main__":
    main()
