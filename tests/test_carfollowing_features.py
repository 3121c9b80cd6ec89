"""The continuous-feature car follower: features, demonstrations, likelihood, posterior, saving."""

import numpy as np
import pandas as pd
import pytest

from birl.domains.carfollowing import load_segments, read_pairs_file, segment_episodes
from birl.domains.carfollowing_features import (
    CANDIDATES,
    FEATURE_NAMES,
    HISTORY_FEATURE_NAMES,
    feasible_candidates,
    feature_demonstrations,
    feature_names,
    lookahead_features,
    lookahead_state,
)
from birl.experiments import carfollowing_features as cff


def test_lookahead_state_golden_values():
    # no stop: s_H = s + v_lead·H − (v H + a H²/2) = 20 + 8·2 − (20 − 2) = 18
    s, dv, v = lookahead_state(20.0, 2.0, 10.0, -1.0, 2.0)
    assert (float(s), float(dv), float(v)) == pytest.approx((18.0, 0.0, 8.0))
    # the follower stops after v/|a| = 1 s and stays: travelled 2 − 1 = 1 m
    s, dv, v = lookahead_state(5.0, 0.0, 2.0, -2.0, 3.0)
    assert (float(s), float(dv), float(v)) == pytest.approx((5.0 + 6.0 - 1.0, -2.0, 0.0))


def test_lookahead_features_golden_values():
    f = lookahead_features(np.array([4.0]), np.array([1.0]), np.array([10.0]),
                           np.array([2.0]), 0.5)[0, 0]  # fmt: skip
    assert f.shape == (len(FEATURE_NAMES),) == (20,)
    named = dict(zip(FEATURE_NAMES, f, strict=True))
    # basis at s = 4, v = 10 (v/10 = 1), Δv = 1, times a = 2
    assert named["a*1"] == pytest.approx(2.0)
    assert named["a*1/s^2"] == pytest.approx(2 / 16)
    assert named["a*(v/10)^2 dv/s^2"] == pytest.approx(2 / 16)
    assert named["a*dv"] == pytest.approx(2.0) and named["a*s/10"] == pytest.approx(0.8)
    assert named["-a^2"] == pytest.approx(-4.0)
    # look-ahead: v_H = 11, v_lead = 9, s_H = 4 + 4.5 − (5 + 0.25) = 3.25, Δv_H = 2
    assert named["-dv_H^2"] == pytest.approx(-4.0)
    assert named["s_H/10"] == pytest.approx(0.325)
    assert named["-1/s_H"] == pytest.approx(-1 / 3.25)
    assert named["-max(dv_H,0)/s_H"] == pytest.approx(-2 / 3.25)
    assert named["s_H v_H/100"] == pytest.approx(3.25 * 11 / 100)


def test_lookahead_behind_an_accelerating_leader_and_the_history_features():
    # leader 8 m/s braking at 2 m/s² stops after 4 s: over H = 2 s it travels 16 − 4 = 12 m
    s, dv, v = lookahead_state(20.0, 2.0, 10.0, 0.0, 2.0, a_lead=-2.0)
    assert (float(s), float(dv), float(v)) == pytest.approx((20 + 12 - 20, 10 - 4, 10))
    # over H = 5 s it stops at 4 s (16 m) and stays
    s, dv, _ = lookahead_state(20.0, 2.0, 10.0, 0.0, 5.0, a_lead=-2.0)
    assert (float(s), float(dv)) == pytest.approx((20 + 16 - 50, 10))
    past = (np.array([1.5]), np.array([-2.0]))
    f = lookahead_features(np.array([20.0]), np.array([2.0]), np.array([10.0]),
                           np.array([-1.0]), 2.0, past)[0, 0]  # fmt: skip
    assert feature_names(True) == FEATURE_NAMES + HISTORY_FEATURE_NAMES and f.shape == (23,)
    base = lookahead_features(np.array([20.0]), np.array([2.0]), np.array([10.0]),
                              np.array([-1.0]), 2.0)[0, 0]  # fmt: skip
    np.testing.assert_array_equal(f[:20], base)
    # a = −1 for 2 s: the follower travels 18 m, reaches 8 m/s; the leader 12 m and 4 m/s
    named = dict(zip(feature_names(True), f, strict=True))
    assert named["-(a-a_prev)^2"] == pytest.approx(-(2.5**2))
    assert named["-dv'_H^2"] == pytest.approx(-16.0)
    assert named["-max(dv'_H,0)/s'_H"] == pytest.approx(-4.0 / 14.0)


def test_feasible_candidates_exclude_running_into_the_leader():
    # s = 2 m, closing at 4 m/s (v = 10): s_H = 2 − 4 − a/2 over 1 s: only a <= −4 keeps it
    # >= 0, beyond the hardest braking, so the hardest braking is the one feasible choice
    ok = feasible_candidates(np.array([2.0, 30.0]), np.array([4.0, 0.0]), np.array([10.0, 10.0]),
                             CANDIDATES, 1.0)  # fmt: skip
    assert ok[0].tolist() == [True] + [False] * (len(CANDIDATES) - 1)
    assert ok[1].all()
    # a follower driven from there brakes as hard as it can, whatever the weights
    st = dict(y_lead=np.array([[17.0, 37.0]]).T, len_lead=np.array([[5.0, 5.0]]).T,
              v_lead=np.array([[6.0, 10.0]]).T)  # fmt: skip
    w = np.stack([W_TRUE, -W_TRUE])
    act = cff._controller(w, 1.0, st)(0, np.array([10.0, 2.0]), np.array([10.0, 10.0]))
    assert act[0] == pytest.approx(CANDIDATES[0])
    free = cff._controller(w, 1.0, st, feasible=False)(0, np.array([10.0, 2.0]),
                                                       np.array([10.0, 10.0]))  # fmt: skip
    assert free[0] > CANDIDATES[0] + 0.1 and act[1] == pytest.approx(free[1])


def test_history_controller_reads_its_own_past_and_the_leaders_only():
    """``a_prev`` is the follower's mean acceleration since its previous decision (0 at the
    first), ``a_lead`` the replayed leader's over the last 0.5 s; frames after ``k`` never
    matter."""
    n = 30
    v_lead = 10.0 - 0.1 * np.arange(n)  # −1 m/s²
    st = dict(y_lead=np.full((1, n), 50.0), len_lead=np.full((1, n), 5.0), v_lead=v_lead[None])
    w = W_HIST[None]
    ctl = cff._controller(w, 1.0, st, history=True)
    gap = np.array([45.0])

    def by_hand(v, a_prev, a_lead):
        f = lookahead_features(gap, v - np.array([v_lead[10]]), v, CANDIDATES, 1.0,
                               (np.array([a_prev]), np.array([a_lead])))[0]  # fmt: skip
        u = f @ W_HIST
        p = np.exp(u - u.max())
        return (p / p.sum()) @ CANDIDATES

    ctl(0, np.array([0.0]), np.array([9.0]))
    later = ctl(10, np.array([0.0]), np.array([10.0]))  # +1 m/s over 10 frames: a_prev = 1
    assert later[0] == pytest.approx(by_hand(np.array([10.0]), 1.0, -1.0))
    st["v_lead"][0, 11:] = np.nan  # the future is not read
    again = cff._controller(w, 1.0, st, history=True)
    again(0, np.array([0.0]), np.array([9.0]))
    assert again(10, np.array([0.0]), np.array([10.0]))[0] == later[0]


def test_feature_demonstrations_take_the_held_mean_acceleration():
    v = 10.0 + 0.1 * np.arange(25)  # +1 m/s² throughout
    seg = pd.DataFrame(dict(segment_id="a", gap=np.linspace(20, 10, 25), dv=0.5, v_vel=v))
    x, a = feature_demonstrations(seg, 10)
    assert x.shape == (2, 3)  # frames 0 and 10 (frame 20 has no 10 frames after it)
    np.testing.assert_allclose(x[:, 2], [10.0, 11.0])
    assert np.all(CANDIDATES[a] == CANDIDATES[np.abs(CANDIDATES - 1.0).argmin()])
    with pytest.raises(ValueError, match="need the columns"):
        feature_demonstrations(seg.drop(columns=["gap"]), 10)
    with pytest.raises(ValueError, match="preceding_vel"):
        feature_demonstrations(seg, 10, history=True)
    seg["preceding_vel"] = 12.0 - 0.2 * np.arange(25)  # −2 m/s²
    x, _ = feature_demonstrations(seg, 10, history=True)
    assert x.shape == (2, 5)
    np.testing.assert_allclose(x[:, 3:], [[0.0, 0.0], [1.0, -2.0]])  # nothing before frame 0


def _simulated(n, w_true, seed=0, horizon=1.0):
    rng = np.random.default_rng(seed)
    x = np.stack([rng.uniform(5, 40, n), rng.normal(0, 1.5, n), rng.uniform(2, 15, n)], -1)
    z, loc, scale = cff._standardised(x, horizon)
    u = z @ w_true
    p = np.exp(u - u.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    a = np.array([rng.choice(len(CANDIDATES), p=row) for row in p])
    return z, a


W_TRUE = np.random.default_rng(5).normal(0, 0.7, len(FEATURE_NAMES))
W_HIST = np.random.default_rng(6).normal(0, 0.3, len(FEATURE_NAMES) + len(HISTORY_FEATURE_NAMES))


def test_laplace_hessian_is_the_derivative_of_the_gradient():
    z, a = _simulated(300, W_TRUE, seed=1)
    w, tril = cff.laplace(z, a, 2.0)
    h = np.linalg.inv(tril @ tril.T)

    def grad(w):
        u = z @ w
        p = np.exp(u - u.max(1, keepdims=True))
        p /= p.sum(1, keepdims=True)
        return -(z[np.arange(len(a)), a] - np.einsum("nk,nkf->nf", p, z)).sum(0) + w / 4.0

    assert np.abs(grad(w)).max() < 1e-2 * np.abs(grad(np.zeros_like(w))).max()  # the MAP
    eps = 1e-5
    fd = np.stack([(grad(w + eps * e) - grad(w - eps * e)) / (2 * eps) for e in np.eye(len(w))])
    np.testing.assert_allclose(fd, h, rtol=1e-4, atol=1e-4 * np.abs(h).max())


@pytest.fixture(scope="module")
def posterior():
    z, a = _simulated(800, W_TRUE, seed=2)
    config = cff.FeatureBIRLConfig(num_warmup=200, num_samples=200, max_samples=1600)
    return z, a, config, cff._sample(z, a, 2.0, 0, config)


def test_posterior_converges_and_covers_the_true_weights(posterior):
    _, _, _, (draws, conv) = posterior
    assert conv["converged"] and conv["rhat_max"] <= 1.01 and conv["ess_bulk_min"] >= 400
    flat = draws.reshape(-1, draws.shape[-1])
    lo, hi = np.quantile(flat, [0.05, 0.95], axis=0)
    inside = (lo <= W_TRUE) & (W_TRUE <= hi)
    # 20 coordinates each in its 90% interval with probability ~0.9: >= 14 fails w.p. < 1%
    assert inside.sum() >= 14, (inside.sum(), lo, hi, W_TRUE)
    # and the draws agree with the Laplace approximation, the likelihood being near-Gaussian
    z, a = posterior[0], posterior[1]
    w, tril = cff.laplace(z, a, 2.0)
    sd = np.sqrt(np.diag(tril @ tril.T))
    # (the mean may sit off the mode along a skewed, heavy-tailed feature: within 0.5 sd)
    np.testing.assert_array_less(np.abs(flat.mean(0) - w) / sd, 0.5)
    np.testing.assert_allclose(flat.std(0) / sd, 1.0, atol=0.2)


def test_posterior_is_deterministic_per_seed(posterior):
    z, a = posterior[0][:200], posterior[1][:200]
    config = cff.FeatureBIRLConfig(num_warmup=30, num_samples=20, max_samples=20)
    first, _ = cff._sample(z, a, 2.0, 7, config)
    np.testing.assert_array_equal(cff._sample(z, a, 2.0, 7, config)[0], first)
    assert not np.array_equal(cff._sample(z, a, 2.0, 8, config)[0], first)


def test_controller_is_the_mean_of_the_boltzmann_actions():
    st = dict(y_lead=np.array([[30.0]]), len_lead=np.array([[5.0]]), v_lead=np.array([[9.0]]))
    w = np.stack([W_TRUE, -W_TRUE])
    act = cff._controller(w, 1.0, st)(0, np.array([0.0]), np.array([10.0]))
    f = lookahead_features(np.array([25.0]), np.array([1.0]), np.array([10.0]), CANDIDATES, 1.0)
    means = []
    for row in w:
        u = f[0] @ row
        p = np.exp(u - u.max())
        means.append((p / p.sum()) @ CANDIDATES)
    assert act[0] == pytest.approx(np.mean(means))


def test_config_checks():
    with pytest.raises(ValueError, match="holds must hold at least one value"):
        cff.FeatureBIRLConfig(holds=())
    with pytest.raises(ValueError, match="inner_folds"):
        cff.FeatureBIRLConfig(inner_folds=1)
    with pytest.raises(TypeError, match="FeatureBIRLConfig"):
        cff.fit_feature_follower(pd.DataFrame(), config=dict(holds=(5,)))


@pytest.mark.slow
def test_fit_on_real_pairs_chooses_by_inner_cv_saves_and_drives(tmp_path):
    pairs = read_pairs_file()
    keep = sorted(pairs["pair_id"].unique())[:8]
    seg = load_segments(pairs.loc[pairs["pair_id"].isin(keep) & (pairs["time"] < 30.0)])
    config = cff.FeatureBIRLConfig(holds=(5, 10), horizons=(1.0,), prior_sds=(5.0,),
                                   num_warmup=200, num_samples=200)  # fmt: skip
    f = cff.fit_feature_follower(seg, seed=1, config=config)
    table = f.selection
    assert len(table) == 4 and table["chosen"].sum() == 1  # holds × histories
    assert f.feasible and f.convergence["infeasible_demonstrations"] >= 0
    best = table.loc[table["mean_rmse_gap_m"].idxmin()]
    assert bool(best["chosen"]) and f.hold == best["hold"]
    assert table["segments"].eq(seg["segment_id"].nunique()).all()  # every segment held out once
    assert f.convergence["converged"]
    back = cff.FeatureFollower.from_saved(f.meta(), f.arrays())
    episodes = segment_episodes(seg)
    from birl.domains.idm import stack_episodes

    st = stack_episodes(episodes)
    y, v = st["y"][:, 0], st["v"][:, 0]
    np.testing.assert_array_equal(f.controller(st)(0, y, v), back.controller(st)(0, y, v))
    bad = dict(f.meta(), feature_names=["x"])
    with pytest.raises(ValueError, match="refit it"):
        cff.FeatureFollower.from_saved(bad, f.arrays())
    # a fit saved before the history features and the feasible rule drives as it was fitted
    if not f.history:
        old = {k: v for k, v in f.meta().items() if k not in ("history", "feasible")}
        legacy = cff.FeatureFollower.from_saved(old, f.arrays())
        assert not legacy.history and not legacy.feasible
