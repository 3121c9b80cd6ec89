"""Shared by the PolicyWalk tests: a small tabular instance and a chain runner."""

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.infer import MCMC

from birl.inference import ExactSolver, PolicyWalk
from birl.models import Demonstrations, Problem, birl_model, optimal_q


def tabular_instance(seed=0, num_demos=20, alpha=2.0, features=None):
    """3 states, 2 actions, random dynamics; demos from a Boltzmann expert for R = (1, −½, 0)."""
    rng = np.random.default_rng(seed)
    t = rng.dirichlet(np.full(3, 0.5), size=(3, 2))
    problem = Problem.from_tabular(t, gamma=0.9, features=features)
    q = np.asarray(optimal_q(problem, jnp.array([1.0, -0.5, 0.0])))
    states = rng.integers(0, 3, num_demos)
    p = np.exp(alpha * (q - q.max(1, keepdims=True)))
    p /= p.sum(1, keepdims=True)
    actions = np.array([rng.choice(2, p=p[s]) for s in states])
    return problem, Demonstrations(states, actions)


def run_chain(
    problem,
    demos,
    *,
    key=0,
    warmup=1000,
    draws=20000,
    chains=2,
    step=0.5,
    adapt=False,
    solver=None,
    **kw,
):
    """``MCMC(PolicyWalk(birl_model, solver))`` run sequentially, no progress bar (``solver``
    defaults to ``ExactSolver()``)."""
    solver = ExactSolver() if solver is None else solver
    mcmc = MCMC(
        PolicyWalk(birl_model, solver=solver, step_size=step, adapt_step_size=adapt),
        num_warmup=warmup,
        num_samples=draws,
        num_chains=chains,
        chain_method="sequential",
        progress_bar=False,
    )
    mcmc.run(jax.random.key(key), problem, demos, **kw)
    return mcmc
