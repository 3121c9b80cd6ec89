"""The solver protocol: both solvers satisfy it, SolveInfo's fields, a solver without commit."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from birl.inference import PolicySolver as ExportedProtocol
from birl.inference.solvers import ExactSolver, PolicySolver, ShiftSolver, SolveInfo
from birl.models import Problem


def _tiny_problem():
    T = np.zeros((2, 2, 2))
    T[0, 0, 0] = T[1, 0, 1] = 1.0  # stay
    T[0, 1, 1] = T[1, 1, 0] = 1.0  # move
    return Problem.from_tabular(T, gamma=0.5)


class _NoCommit:
    """The methods of a solver, but ``commit``."""

    def init(self, problem, reward, rng_key):
        return ()

    def propose(self, problem, state, reward, j, delta, rng_key):
        return state, None, None

    def q_values(self, problem, state, reward):
        return None


def test_exact_solver_satisfies_the_protocol_and_the_shift_capability():
    solver = ExactSolver()
    assert isinstance(solver, PolicySolver)
    assert isinstance(solver, ShiftSolver)
    assert ExportedProtocol is PolicySolver


def test_trpo_solver_satisfies_the_protocol():
    from birl.inference.solvers.trpo import TRPOSolver

    solver = TRPOSolver(lambda s, a, rng: s)
    assert isinstance(solver, PolicySolver)
    assert not isinstance(solver, ShiftSolver)


def test_a_solver_without_commit_fails_the_protocol_check():
    assert not isinstance(_NoCommit(), PolicySolver)
    assert not isinstance(object(), PolicySolver)


def test_solve_info_fields_from_a_proposal():
    assert SolveInfo._fields == ("solver_called", "num_switches")
    problem, solver = _tiny_problem(), ExactSolver()
    reward = jnp.array([0.0, 1.0], problem.transition.dtype)
    state = solver.init(problem, reward)
    new = reward.at[1].set(-1.0)  # state 0 now prefers to stay: a switch
    prop, q, info = jax.jit(lambda s: solver.propose(problem, s, new, 1, -2.0))(state)
    assert isinstance(info, SolveInfo)
    assert info.solver_called.shape == () and info.solver_called.dtype == jnp.bool_
    assert info.num_switches.shape == () and info.num_switches.dtype == jnp.int32
    assert bool(info.solver_called) and int(info.num_switches) >= 1
    assert q.shape == (2, 2)
    kept = solver.commit(problem, state, prop, new, jnp.array(False))
    np.testing.assert_array_equal(kept.policy, state.policy)


def test_commit_of_trpo_selects_the_proposal_or_the_state():
    from birl.inference.solvers.trpo import TRPOSolver
    from birl.inference.solvers.trpo_cache import TRPOPolicyState

    solver = TRPOSolver(lambda s, a, rng: s)
    old = TRPOPolicyState(*(jnp.zeros((2,)) for _ in TRPOPolicyState._fields))
    new = TRPOPolicyState(*(jnp.ones((2,)) for _ in TRPOPolicyState._fields))
    took = solver.commit(None, old, new, None, jnp.array(True))
    kept = solver.commit(None, old, new, None, jnp.array(False))
    assert all(bool(jnp.all(a == 1.0)) for a in took)
    assert all(bool(jnp.all(a == 0.0)) for a in kept)


def test_importing_the_solvers_package_does_not_import_torch():
    code = (
        "import sys; import birl.inference.solvers as s; from birl.inference.solvers import "
        "trpo_cache, trpo_config, trpo_policy, trpo_rollout, trpo_transition; "
        "print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", out


@pytest.mark.parametrize("name", ["TRPOSolver", "TRPOConfig"])
def test_the_trpo_names_load_lazily(name):
    import birl.inference
    import birl.inference.solvers

    assert getattr(birl.inference.solvers, name) is getattr(birl.inference, name)
    with pytest.raises(AttributeError, match="has no attribute 'NoSolver'"):
        birl.inference.solvers.NoSolver  # noqa: B018


def test_exact_proposal_never_reads_the_stale_work_space():
    """The low-rank work space a state carries between steps holds the factors of earlier
    proposals; a proposal that re-solves reads only the factors it wrote itself, so its
    policy, values and committed state are those of a proposal from a zeroed work space."""
    from birl.domains import objectworld

    problem = objectworld.levine(n=6, determinism=0.7, seed=0).problem
    solver = ExactSolver()
    reward = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, problem.num_states), jnp.float32)
    state = solver.init(problem, reward)
    dirty = state._replace(
        scratch_u=jnp.full_like(state.scratch_u, 1e3),
        scratch_w=jnp.full_like(state.scratch_w, -7.0),
    )
    j = int(jnp.argmax(reward))  # a big move of the best state's reward: a stale policy
    new = reward.at[j].set(-5.0)
    run = jax.jit(lambda st: solver.propose(problem, st, new, j, new[j] - reward[j]))
    (p0, q0, i0), (p1, q1, _) = run(state), run(dirty)
    assert int(i0.num_switches) > 0
    np.testing.assert_array_equal(np.asarray(p0.policy), np.asarray(p1.policy))
    np.testing.assert_array_equal(np.asarray(q0), np.asarray(q1))
    commit = jax.jit(lambda st, p: solver.commit(problem, st, p, new, jnp.array(True)))
    c0, c1 = commit(state, p0), commit(dirty, p1)
    np.testing.assert_array_equal(np.asarray(c0.inverse), np.asarray(c1.inverse))
    np.testing.assert_array_equal(np.asarray(c0.value), np.asarray(c1.value))
