"""The highway pipeline's costs: loader rows/s, A–B–C extraction, BIRL per scenario.

1. :func:`read_ngsim` on a synthetic 1 M-row file in the raw 18-column format (the generator
   of ``benchmarks/highway_loader.py``), with and without smoothing: rows/s.
2. :func:`extract_abc` on that frame (its lanes never change, so no merge is found: the cost
   of the scan) and on frames that hold merges: ``--merges`` kinematic merges of
   :func:`birl.domains.highway.synthetic_merges` and, when present, the shipped simulated
   I-80 file.
3. BIRL per scenario on the 625-state problem (PolicyWalk with the exact solver): the
   transition model's build time, then for ``--scenarios`` scenarios the wall time of
   ``fit_scenario`` (``--chains`` chains, compile included) and the proposals/s of the
   sampling alone (the difference between a run of ``--draws`` iterations per chain and one
   of 12).

    .venv/bin/python benchmarks/highway.py [--rows 1000000] [--merges 200] [--scenarios 3]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from functools import partial
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402
from highway_loader import synthetic_ngsim  # noqa: E402  (benchmarks/ is on sys.path)

from birl.domains.highway import (  # noqa: E402
    build_highway_model,
    scenario_arrays,
    shipped_simulation,
    synthetic_merges,
)
from birl.domains.highway_extract import extract_abc, smoothing_default  # noqa: E402
from birl.domains.ngsim import read_ngsim, smooth_kinematics, write_ngsim  # noqa: E402
from birl.experiments.driving import DrivingBIRLConfig, thinning_for  # noqa: E402
from birl.experiments.highway import fit_scenario  # noqa: E402


def _birl(warmup: int, samples: int, chains: int) -> DrivingBIRLConfig:
    """``chains`` chains of ``warmup + samples`` iterations, not extended (no convergence
    rounds: the benchmark times a fixed number of proposals)."""
    return DrivingBIRLConfig(num_warmup=warmup, num_samples=samples, max_samples=samples,
                             num_chains=chains, thinning=thinning_for(samples),
                             predictive_draws=0, progress=False)  # fmt: skip


def _timed(label: str, fn, rows: int | None = None):
    t = time.perf_counter()
    out = fn()
    dt = time.perf_counter() - t
    rate = f" {rows / dt:12,.0f} rows/s" if rows else ""
    print(f"{label:<52s} {dt:8.2f} s{rate}", flush=True)
    return out, dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--merges", type=int, default=200)
    ap.add_argument("--scenarios", type=int, default=3)
    ap.add_argument("--draws", type=int, default=2000)
    ap.add_argument("--chains", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    print(f"cpus: {os.cpu_count()}, load average: {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "trajectories-synthetic.txt"
        write_ngsim(synthetic_ngsim(args.rows, rng), path)
        print(f"synthetic file: {args.rows:,} rows, {path.stat().st_size / 2**20:.1f} MiB")
        _timed("read_ngsim(smooth=False)", lambda: read_ngsim(path, smooth=False), args.rows)
        df, _ = _timed("read_ngsim(smooth=True)", lambda: read_ngsim(path), args.rows)
        res, _ = _timed("extract_abc (1 M rows, no merges)", lambda: extract_abc(df), len(df))
        print(f"  scenarios found: {len(res.scenarios)}")
    merges = smooth_kinematics(synthetic_merges(args.merges, rng))
    res, _ = _timed(
        f"extract_abc ({args.merges} synthetic merges, {len(merges):,} rows)",
        lambda: extract_abc(merges),
        len(merges),
    )
    print(f"  scenarios: {len(res.scenarios)}, risk-prone: {int(res.scenarios.risk_prone.sum())}")
    sim = shipped_simulation()
    if sim is not None:
        # the package's smoothing rule: a simulated file is read as it is (exact kinematics)
        df, _ = _timed(
            f"read_ngsim({sim.name}, smooth=False)", lambda: read_ngsim(sim, smooth=False)
        )
        if smoothing_default(df):
            df = smooth_kinematics(df)
        res, _ = _timed(
            f"extract_abc (shipped, {len(df):,} rows)", lambda: extract_abc(df), len(df)
        )
        print(
            f"  scenarios: {len(res.scenarios)}, risk-prone: {int(res.scenarios.risk_prone.sum())}"
        )
    model, _ = _timed(
        "build_highway_model (625 states, K = 15, 200 samples)",
        lambda: build_highway_model(res.trajectories, rng=np.random.default_rng(0)),
    )
    pool = res.risk_prone if res.scenarios.risk_prone.any() else res
    ids = pool.scenarios.sort_values("n_frames", ascending=False)["scenario_id"][: args.scenarios]
    for sid in ids:
        arr, key = scenario_arrays(pool.trajectories, int(sid)), jax.random.key(int(sid))
        short = partial(fit_scenario, model, arr, key, birl=_birl(0, 12, args.chains))
        full = _birl(300, args.draws, args.chains)
        (_, demos), t_short = _timed(f"  scenario {sid}: fit_scenario, 12 draws", short)
        label = f"  scenario {sid}: fit_scenario, {args.chains} × (300 + {args.draws}) draws"
        (res_fit, _), t_full = _timed(label, partial(fit_scenario, model, arr, key, birl=full))
        rate = args.chains * (300 + args.draws - 12) / max(t_full - t_short, 1e-9)
        print(
            f"    {demos.num_pairs} demonstrations, {rate:,.0f} proposals/s sampling, "
            f"acceptance {res_fit.acceptance_rate:.2f}, solver calls {res_fit.solver_calls}"
        )


if __name__ == "__main__":
    main()
