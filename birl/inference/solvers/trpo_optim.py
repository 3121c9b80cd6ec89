"""The optimiser of the TRPO solver (PyTorch): the policy's Fisher products, CG, the step.

**One TRPO iteration** (Schulman et al. 2015), on ``batch_size`` steps of
``batch_size // horizon`` rollouts of the domain simulator from uniform random starts:

1. Advantages. ``advantage="model"``: estimate the Gaussian policy's tabular transition
   ``T_π[s, s']`` by Monte Carlo (``policy_samples`` actions per state through the
   simulator), solve ``V^π = (I − γT_π)⁻¹ R`` exactly, and take the TD errors
   ``δ_t = r_t + γV^π(s_{t+1}) − V^π(s_t)`` (``r_t = R(s_t)``); ``advantage="critic"``: the
   same with a value MLP ``V_φ`` fitted by L-BFGS regression on the λ-returns. Then GAE(λ):
   ``Â_t = Σ_l (γλ)^l δ_{t+l}`` (truncated at the horizon), normalised to mean 0, std 1.
2. Surrogate ``L(θ) = mean_t[π_θ(u_t|s_t) / π_old(u_t|s_t) · Â_t]`` and its gradient ``g``.
3. Natural-gradient direction ``x ≈ (F + λI)⁻¹ g`` by ``cg_iters`` conjugate-gradient steps
   on Fisher-vector products, ``F`` the Hessian of the mean KL over the batch's states at
   ``θ_old``. For the Gaussian MLP policy ``F = Jᵀ diag(w/σ²) J + 2 e_ℓ e_ℓᵀ`` with ``J`` the
   (S × P) Jacobian of the state means (one vectorised backward pass,
   :func:`mlp_jacobian`), so each product is two matrix–vector products
   (:func:`gaussian_fisher_product`); the P × P Fisher is never formed. The generic double
   backprop ``F v = ∇_θ (∇_θ KL̄ · v)`` (:func:`fisher_vector_product`) gives the same
   products (tested), about 4× slower on a warm re-solve (the changelog has the figures).
4. Full step ``β x`` with ``β = sqrt(2 max_kl / xᵀ(F + λI)x)``; backtracking line search
   ``θ_old + ratio^k β x``, ``k = 0..max_backtracks−1``: the first step with
   ``KL̄ ≤ max_kl`` and ``L > L(θ_old)`` is accepted, else the policy stays.

A non-finite loss, gradient, step or value, non-finite warm-start parameters, or an accepted
KL far beyond the bound raise :class:`TRPODivergenceError` rather than corrupting a chain.

``torch`` is imported on first use (:class:`_LazyTorch`), so that importing this module does
not load it.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np

from birl import require_extra
from birl.inference.solvers.trpo_config import TRPOConfig
from birl.inference.solvers.trpo_policy import action_scale, mlp_forward
from birl.models.host_mdp import improvement_loop
from birl.models.problem import Problem

require_extra("the TRPO solver (solver='trpo', method birl-trpo)", ("torch",), "trpo")

__all__ = [
    "TRPODivergenceError",
    "conjugate_gradient",
    "fisher_vector_product",
    "fit_means",
    "gaussian_fisher_product",
    "gaussian_kl",
    "gaussian_log_prob",
    "init_params",
    "lifted_optimal_means",
    "mlp_jacobian",
    "trpo_step",
]


class _LazyTorch:
    """``torch``, imported on its first use, so that importing this module (as the method
    registry does to see whether TRPO is offered) does not load torch."""

    def __getattr__(self, name):
        import torch as module

        globals()["torch"] = module
        return getattr(module, name)


torch = _LazyTorch()


_LOG_2PI = math.log(2.0 * math.pi)


class TRPODivergenceError(RuntimeError):
    """TRPO produced non-finite numbers or left its trust region: the policy is unusable."""


def _activation(config: TRPOConfig):
    return torch.tanh if config.activation == "tanh" else torch.relu


@contextlib.contextmanager
def _single_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # torch's LAPACK on one thread: numpy's threaded BLAS is slow next to torch on a busy CPU.
    return torch.linalg.solve(torch.tensor(a), torch.tensor(b)).numpy()


def _inverse(a: np.ndarray) -> np.ndarray:
    """``a⁻¹`` by torch's LAPACK on one thread (the kernel state's ``(I − γT_π)⁻¹``)."""
    with _single_thread():
        return torch.linalg.inv(torch.tensor(a)).numpy()


def init_params(num_features: int, config: TRPOConfig, generator, log_std=None):
    """Fresh flat parameters (float64 tensor): Glorot-uniform weights, zero biases, the output
    layer scaled by 0.01 (near-constant initial mean, as in garage/sb3), ``ℓ = log_std``
    (default ``config.init_log_std``, else 0.5: see :class:`TRPOConfig`); ``generator`` is a
    ``torch.Generator``."""
    if log_std is None:
        log_std = 0.5 if config.init_log_std is None else config.init_log_std
    sizes = [int(num_features), *config.hidden_sizes, 1]
    parts = []
    for layer, (i, o) in enumerate(zip(sizes[:-1], sizes[1:])):
        bound = math.sqrt(6.0 / (i + o)) * (0.01 if layer == len(sizes) - 2 else 1.0)
        w = (2.0 * torch.rand(o * i, generator=generator, dtype=torch.float64) - 1.0) * bound
        parts += [w, torch.zeros(o, dtype=torch.float64)]
    parts.append(torch.full((1,), float(log_std), dtype=torch.float64))
    return torch.cat(parts)


def gaussian_log_prob(u, mean, log_std):
    """``log N(u; mean, exp(log_std)²)`` on the real line."""
    return -0.5 * ((u - mean) / torch.exp(log_std)) ** 2 - log_std - 0.5 * _LOG_2PI


def gaussian_kl(mean0, log_std0, mean1, log_std1):
    """``KL(N(μ0, σ0²) ‖ N(μ1, σ1²)) = ℓ1 − ℓ0 + (σ0² + (μ0 − μ1)²) / 2σ1² − ½``."""
    var0, var1 = torch.exp(2.0 * log_std0), torch.exp(2.0 * log_std1)
    return log_std1 - log_std0 + (var0 + (mean0 - mean1) ** 2) / (2.0 * var1) - 0.5


def fisher_vector_product(kl_fn, theta, damping: float):
    """``v ↦ (F + λI) v`` with ``F`` the Hessian of ``kl_fn`` at ``theta`` (double backprop).

    ``kl_fn(θ)`` is the mean KL(π_{θ_old} ‖ π_θ) with ``θ_old = theta``, whose Hessian at
    ``θ_old`` is the Fisher information. The first derivative's graph is built once and
    reused for every product.
    """
    th = theta.detach().clone().requires_grad_(True)
    (grad_kl,) = torch.autograd.grad(kl_fn(th), th, create_graph=True)

    def product(v):
        (hv,) = torch.autograd.grad(grad_kl @ v, th, retain_graph=True)
        return hv + damping * v

    return product


def mlp_jacobian(theta, x, hidden_sizes, activation: str = "tanh"):
    """``(f_θ(x), ∂f_θ(x)/∂θ)`` of the flat-parameter MLP: shapes (S,) and (S, P).

    One forward and one backward pass over the states, vectorised (per-state gradients of
    the scalar output, layer by layer: ``∂f/∂W_l = g_l ⊗ h_{l−1}``, ``∂f/∂b_l = g_l``); the
    last column, for ``ℓ``, is zero. ``activation`` is ``"tanh"`` or ``"relu"``. Faster than
    ``torch.func``'s ``jacrev`` at TRPO's sizes (``benchmarks/trpo_jacobian.py``).
    """
    sizes = [x.shape[-1], *hidden_sizes, 1]
    hs, pre, off = [x], [], 0
    weights = []
    for layer, (i, o) in enumerate(zip(sizes[:-1], sizes[1:])):
        w = theta[off : off + o * i].reshape(o, i)
        b = theta[off + o * i : off + o * i + o]
        off += o * i + o
        weights.append(w)
        z = hs[-1] @ w.T + b
        pre.append(z)
        if layer < len(sizes) - 2:
            hs.append(torch.tanh(z) if activation == "tanh" else torch.relu(z))
    out = pre[-1][:, 0]
    S, parts = x.shape[0], []
    g = torch.ones((S, 1), dtype=theta.dtype)  # ∂f/∂z of the output layer
    for layer in range(len(weights) - 1, -1, -1):
        h_in = hs[layer]
        parts.append(g)  # ∂f/∂b_l
        parts.append((g[:, :, None] * h_in[:, None, :]).reshape(S, -1))  # ∂f/∂W_l
        if layer:
            g = g @ weights[layer]
            g = g * (1.0 - hs[layer] ** 2) if activation == "tanh" else g * (pre[layer - 1] > 0)
    parts.reverse()
    parts.append(torch.zeros((S, 1), dtype=theta.dtype))
    return out, torch.cat(parts, dim=1)


def gaussian_fisher_product(jacobian, weights, log_std, damping: float):
    """``v ↦ (F + λI) v`` for the Gaussian MLP policy, from the mean's Jacobian ``J`` (S, P).

    The Hessian of the state-weighted mean KL at ``θ_old`` — the policy's Fisher — is
    ``F = Jᵀ diag(w / σ²) J + 2 e_ℓ e_ℓᵀ`` (``σ = exp(ℓ_old)``, ``Σ w = 1``; the mean–``ℓ``
    cross terms vanish at ``θ_old``). Each product is two matrix–vector products with ``J``;
    ``F`` itself (P × P) is never formed. It equals :func:`fisher_vector_product` of the mean
    KL (tested), at a fraction of the cost of double backpropagation.
    """
    scale = weights * torch.exp(-2.0 * log_std)
    total = float(weights.sum())

    def product(v):
        hv = jacobian.T @ (scale * (jacobian @ v))  # a new tensor: safe to update in place
        hv[-1] += 2.0 * total * v[-1]
        return hv + damping * v

    return product


def conjugate_gradient(matvec, b, iters: int, residual_tol: float = 1e-10):
    """Approximate ``A⁻¹ b`` for symmetric positive-definite ``A`` given as ``matvec``.

    Hestenes–Stiefel CG from ``x = 0``: ``iters`` steps at most, stopping once ``‖r‖² <
    residual_tol``; exact after ``dim`` steps in exact arithmetic.
    """
    x, r, p = torch.zeros_like(b), b.clone(), b.clone()
    rr = r @ r
    for _ in range(int(iters)):
        if rr < residual_tol:
            break
        ap = matvec(p)
        alpha = rr / (p @ ap)
        x, r = x + alpha * p, r - alpha * ap
        rr_new = r @ r
        p, rr = r + (rr_new / rr) * p, rr_new
    return x


def _diverged(what: str, iteration: int):
    return TRPODivergenceError(
        f"TRPO diverged at iteration {iteration}: {what}. The cached policy is unusable; "
        "lower max_kl, raise cg_damping, or check the reward and simulator for non-finite values"
    )


def trpo_step(theta, x, states, u, advantages, config: TRPOConfig, *, iteration: int = 0):
    """One TRPO update (steps 2–4 of the module docstring).

    Parameters
    ----------
    theta : tensor (P,) float64
    x : tensor (S, F) — network inputs of every state
    states : int array (N,); u : tensor (N,); advantages : tensor (N,)

    Returns
    -------
    (theta_new, accepted, kl, improvement, expected_improvement, backtracks)
    """
    act, hs = _activation(config), config.hidden_sizes
    idx = torch.as_tensor(states, dtype=torch.long)
    S, n = x.shape[0], idx.numel()
    weights = torch.bincount(idx, minlength=S).to(torch.float64) / n
    with torch.no_grad():
        mean_old, jac = mlp_jacobian(theta, x, hs, config.activation)
        log_std_old = theta[-1]
        logp_old = gaussian_log_prob(u, mean_old[idx], log_std_old)

    def surrogate(th):
        logp = gaussian_log_prob(u, mlp_forward(th, x, hs, act)[idx], th[-1])
        return torch.mean(torch.exp(logp - logp_old) * advantages)

    def mean_kl(th):
        return weights @ gaussian_kl(mean_old, log_std_old, mlp_forward(th, x, hs, act), th[-1])

    with torch.no_grad():
        # ∇L at θ_old (ratios 1): mean_t Â_t ∇log π, with ∂log π/∂μ = (u − μ)/σ² through J and
        # ∂log π/∂ℓ = z² − 1, z = (u − μ)/σ.
        z = (u - mean_old[idx]) / torch.exp(log_std_old)
        per_state = torch.zeros(S, dtype=torch.float64).index_add_(0, idx, advantages * z)
        g = jac.T @ (per_state / (n * torch.exp(log_std_old)))
        g[-1] = torch.mean(advantages * (z**2 - 1.0))
        loss = float(surrogate(theta))
    if not (math.isfinite(loss) and torch.all(torch.isfinite(g))):
        raise _diverged(f"surrogate loss {loss} or its gradient is not finite", iteration)
    if float(g @ g) < 1e-24:  # nothing to improve (e.g. a constant reward)
        return theta, False, 0.0, 0.0, 0.0, 0
    fvp = gaussian_fisher_product(jac, weights, log_std_old, config.cg_damping)
    direction = conjugate_gradient(fvp, g, config.cg_iters)
    shs = float(direction @ fvp(direction))
    if not (math.isfinite(shs) and torch.all(torch.isfinite(direction))):
        raise _diverged(f"the natural-gradient step is not finite (xᵀFx = {shs})", iteration)
    if shs <= 1e-24:
        return theta, False, 0.0, 0.0, 0.0, 0
    full = math.sqrt(2.0 * config.max_kl / shs) * direction
    expected = float(g @ full)
    with torch.no_grad():
        for k in range(config.max_backtracks):
            frac = config.backtrack_ratio**k
            cand = theta + frac * full
            new_loss, kl = float(surrogate(cand)), float(mean_kl(cand))
            if math.isfinite(new_loss) and kl <= config.max_kl and new_loss > loss:
                if not (torch.all(torch.isfinite(cand)) and kl <= 1.5 * config.max_kl):
                    raise _diverged(f"accepted step has KL {kl} (bound {config.max_kl})", iteration)
                return cand, True, kl, new_loss - loss, expected * frac, k
    return theta, False, 0.0, 0.0, expected, config.max_backtracks


def lifted_optimal_means(problem: Problem, reward) -> np.ndarray:
    """Means ``μ_{π*(s)}`` of the lifted MDP's optimal candidates, shape (S,) (host side).

    Howard's policy iteration in float64 (the kit's
    :func:`birl.models.host_mdp.improvement_loop`) with torch's solve and a switching
    threshold relative to ``max|Q|`` — a host callback must not call back into JAX, and this
    tie-breaking is the one the lifted start has always used (the kit's
    :func:`~birl.models.host_mdp.host_policy_iteration`, absolute tolerance and numpy's solve,
    breaks ties between equally good candidates differently). Unconverged after
    ``10·(S + K)`` evaluations, the last policy is used.
    """
    t, r = np.asarray(problem.transition, dtype=float), np.asarray(reward, dtype=float)
    S, K = t.shape[:2]
    rows, gamma = np.arange(S), problem.gamma
    out, _ = improvement_loop(
        lambda p, _: _solve(np.eye(S) - gamma * t[rows, p], r),
        lambda v: r[:, None] + gamma * np.einsum("skt,t->sk", t, v),
        lambda v, q: 1e-10 * max(1.0, np.abs(q).max()),
        np.zeros(S, np.int64),
        max_iter=10 * (S + K),
    )
    return np.asarray(problem.means, dtype=float)[out.policy]


def fit_means(theta, x, problem: Problem, targets, config: TRPOConfig):
    """Behaviour cloning of the policy mean onto ``targets`` (S,) by L-BFGS; ``ℓ`` unchanged.

    Loss ``mean_s 1 − cos(a_s − μ*_s)`` on a circle (blind to whole turns), ``mean_s ((a_s −
    μ*_s)/w)²`` on an interval, with ``a_s = c + w·f_θ(x̂_s)``.
    """
    (c, w), act = action_scale(problem.action_space), _activation(config)
    target = torch.as_tensor(np.asarray(targets, dtype=float))
    th = theta.detach().clone().requires_grad_(True)
    opt = torch.optim.LBFGS(
        [th], max_iter=config.init_fit_iterations, line_search_fn="strong_wolfe"
    )

    def closure():
        opt.zero_grad()
        a = c + w * mlp_forward(th, x, config.hidden_sizes, act)
        if problem.action_space.circular:
            loss = torch.mean(1.0 - torch.cos(a - target))
        else:
            loss = torch.mean(((a - target) / w) ** 2)
        loss.backward()
        return loss

    with _single_thread():
        opt.step(closure)
    fitted = th.detach()
    fitted[-1] = theta[-1]
    return fitted if torch.all(torch.isfinite(fitted)) else theta


def _improve(theta, x, problem: Problem, targets, config: TRPOConfig):
    """The policy-improvement step of a warm re-solve (see :func:`trpo_solve`).

    Moves the policy's mean to ``targets`` where they are finite and holds it elsewhere by
    minimum-norm Gauss–Newton steps on the normalised means: ``Δθ = −Jᵀ (J Jᵀ + λI)⁻¹ e``
    with ``e = f_θ(x̂) − y`` over all states and ``J`` their Jacobian (:func:`mlp_jacobian`),
    i.e. the smallest parameter change that meets every target to first order, the system
    solved by conjugate gradient on products with ``J`` and ``Jᵀ``. A step that does
    not lower ``‖e‖`` is halved (up to 10 times); ``config.improve_fit_iterations`` steps at
    most, stopping once ``max |e|`` is below 10% of the policy's std (the TRPO iterations
    that follow refine the mean anyway). On a circle a target is taken at its image nearest
    the current mean; ``ℓ`` is unchanged.
    """
    S = problem.num_states
    if targets.shape != (S,):
        raise ValueError(f"targets must have shape ({S},); got {targets.shape}")
    move = np.isfinite(targets)
    if not move.any():
        return theta
    space, (c, w) = problem.action_space, action_scale(problem.action_space)
    hs, name, act = config.hidden_sizes, config.activation, _activation(config)
    with torch.no_grad():
        f, jac = mlp_jacobian(theta, x, hs, name)
        current = c + w * f.numpy()
        goal = np.where(move, targets, current)
        if space.circular:
            half = 0.5 * space.width
            goal = current + (np.mod(goal - current + half, space.width) - half)
        y = torch.as_tensor((goal - c) / w)
        tol = 0.1 * float(torch.exp(theta[-1]))
        err = f - y
        for it in range(config.improve_fit_iterations):
            if float(err.abs().max()) < tol:
                break
            if it:
                jac = mlp_jacobian(theta, x, hs, name)[1]
            # (J Jᵀ + λI) z = e by conjugate gradient on products with J and Jᵀ (cheaper than
            # forming the S × S Gram matrix); then Δθ = −Jᵀ z
            lam = 1e-8 + 1e-6 * float((jac * jac).sum()) / S

            def gram(v, jac=jac, lam=lam):
                return jac @ (jac.T @ v) + lam * v

            step = -(jac.T @ conjugate_gradient(gram, err, 4 * len(hs) + 20))
            norm, frac = float(err @ err), 1.0
            for _ in range(10):
                cand = theta + frac * step
                f_new = mlp_forward(cand, x, hs, act)
                if float((f_new - y) @ (f_new - y)) < norm:
                    break
                frac *= 0.5
            else:
                break  # no step lowers the error: keep the best parameters so far
            theta, err = cand, f_new - y
    if not torch.all(torch.isfinite(theta)):
        raise _diverged("the improvement step's fit of the mean is not finite", 0)
    return theta


class _Critic:
    """Value MLP ``V_φ(x̂_s)`` fitted by L-BFGS to λ-returns (``advantage="critic"``)."""

    def __init__(self, x, config, generator):
        self.x, self.config, self.act = x, config, _activation(config)
        self.phi = init_params(x.shape[1], config, generator)

    def values(self):
        with torch.no_grad():
            return mlp_forward(self.phi, self.x, self.config.hidden_sizes, self.act).numpy()

    def fit(self, states, targets):
        phi = self.phi.clone().requires_grad_(True)
        idx = torch.as_tensor(states.reshape(-1), dtype=torch.long)
        y = torch.as_tensor(targets.reshape(-1), dtype=torch.float64)
        opt = torch.optim.LBFGS(
            [phi], max_iter=self.config.critic_iterations, line_search_fn="strong_wolfe"
        )

        def closure():
            opt.zero_grad()
            pred = mlp_forward(phi, self.x, self.config.hidden_sizes, self.act)[idx]
            loss = torch.mean((pred - y) ** 2)
            loss.backward()
            return loss

        opt.step(closure)
        if torch.all(torch.isfinite(phi)):
            self.phi = phi.detach()
