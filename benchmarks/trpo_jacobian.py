"""The TRPO step's Jacobian of the policy mean: the hand-written backward pass against torch.func.

Every TRPO iteration needs ``J = ∂f_θ(x̂_s)/∂θ`` (S × P) of the policy MLP's mean at every
state (the Fisher products and the policy gradient of
:func:`~birl.inference.solvers.trpo_optim.trpo_step`, the improvement step's Gauss–Newton
fit). :func:`~birl.inference.solvers.trpo_optim.mlp_jacobian` writes the backward pass by hand
(one vectorised pass over the states); the alternatives are ``torch.func``:

* ``jacrev`` — reverse mode over the whole (S,) output, ``jacrev(f)(θ)``;
* ``vmap(jacrev)`` — the per-state gradient of the scalar output, vectorised over the states.

(Forward mode, ``jacfwd``, pushes P ≫ S tangents and is slower still.)

On the sizes TRPO uses — the thesis Object-World settings 1–5 (S = 16…100 states, inputs the
standardised features and the one-hot states), the default (32, 32) tanh MLP, and the tests'
(8,) — it prints the median time of each (torch on one thread, as during a solve), the ratio
of each ``torch.func`` variant to the hand-written pass, and the largest difference between
their Jacobians. Run: ``python benchmarks/trpo_jacobian.py [--repeats N]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from torch.func import jacrev, vmap

from birl.inference.solvers.trpo_optim import mlp_jacobian
from birl.inference.solvers.trpo_policy import mlp_forward, num_parameters

#: (label, states S, network inputs F): the thesis settings 1–5 (F = 4 features + S one-hot)
SIZES = [(f"setting {i}", s, s + 4) for i, s in enumerate((16, 25, 36, 64, 100), start=1)]
HIDDEN = [(32, 32), (8,)]


def _median_seconds(fn, repeats: int) -> float:
    fn()  # warm-up (torch.func builds its transforms on the first call)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def compare(S: int, F: int, hidden, repeats: int, rng) -> dict:
    """``{method: (seconds, max |J − J_hand|)}`` for one size."""
    x = torch.tensor(rng.normal(size=(S, F)))
    theta = torch.tensor(rng.normal(size=num_parameters(F, hidden)) * 0.3)

    def forward(th):
        return mlp_forward(th, x, hidden, torch.tanh)

    def per_state(th, row):
        return mlp_forward(th, row[None, :], hidden, torch.tanh)[0]

    methods = {
        "hand-written": lambda: mlp_jacobian(theta, x, hidden, "tanh")[1],
        "jacrev": lambda: jacrev(forward)(theta),
        "vmap(jacrev)": lambda: vmap(jacrev(per_state), in_dims=(None, 0))(theta, x),
    }
    with torch.no_grad():
        ref = methods["hand-written"]()
    out = {}
    for name, fn in methods.items():
        seconds = _median_seconds(fn, repeats)
        out[name] = (seconds, float((fn() - ref).abs().max()))
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    print(f"torch {torch.__version__}, one thread; median of {args.repeats} calls")
    head = f"{'size':<11}{'hidden':<10}{'S':>4}{'P':>6}  {'hand-written':>13}"
    others = ("jacrev", "vmap(jacrev)")
    print(head + "".join(f"{name + ' (×)':>22}" for name in others) + f"{'max |ΔJ|':>11}")
    worst = np.inf
    for hidden in HIDDEN:
        for label, S, F in SIZES:
            res = compare(S, F, hidden, args.repeats, rng)
            hand = res["hand-written"][0]
            line = f"{label:<11}{str(hidden):<10}{S:>4}{num_parameters(F, hidden):>6}"
            line += f"  {1e6 * hand:>10.0f} µs"
            for name in others:
                t = res[name][0]
                worst = min(worst, t / hand)
                line += f"{1e6 * t:>11.0f} µs ({t / hand:4.1f})"
            line += f"{max(d for _, d in res.values()):>11.1e}"
            print(line)
    print(f"fastest torch.func variant / hand-written, smallest ratio over the sizes: {worst:.2f}")


if __name__ == "__main__":
    main()
