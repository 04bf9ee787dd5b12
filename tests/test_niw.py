"""Per-timestep NIW fits with the GMM prior: against a float64 NumPy reference, recovery of
known linear systems, M = 1, the per-timestep prior's choice of component, masks, vmap."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp

from gpsjax.dynamics import (
    DynamicsConfig,
    LinearGaussianDynamics,
    condition_on_xu,
    fit_dynamics,
    fit_dynamics_all,
    fit_dynamics_from_gmm,
    fit_gmm_on_points,
    fit_prior_gmm,
    prior_log_weights,
    timestep_prior,
    transition_points,
)

fit_one = jax.jit(fit_dynamics, static_argnames="config")
fit_all = jax.jit(fit_dynamics_all, static_argnames="config")
fit_from_gmm = jax.jit(fit_dynamics_from_gmm, static_argnames="config")
prior_gmm = jax.jit(fit_prior_gmm, static_argnames="config")

SMALL = DynamicsConfig(num_components=3, em_iters=10, min_samples_per_component=0.0)


def _rollouts(rng, A, B, c, M, x0_mean, x0_std, noise, u_std=1.0):
    """Rollouts of x_{t+1} = A_t x_t + B_t u_t + c_t + noise. A: [T, dx, dx] -> X: [M, T+1, dx], U: [M, T, du]."""
    T, dx, du = B.shape
    X = np.zeros((M, T + 1, dx))
    U = rng.normal(size=(M, T, du)) * u_std
    X[:, 0] = x0_mean + x0_std * rng.normal(size=(M, dx))
    for t in range(T):
        X[:, t + 1] = X[:, t] @ A[t].T + U[:, t] @ B[t].T + c[t] + noise * rng.normal(size=(M, dx))
    return X, U


def _random_system(rng, T, dx, du, scale=0.5):
    A = np.eye(dx) * 0.7 + scale * rng.normal(size=(T, dx, dx)) / np.sqrt(dx)
    B = rng.normal(size=(T, dx, du))
    c = rng.normal(size=(T, dx))
    return A, B, c


def _assert_sym_pd(S):
    S = np.asarray(S)
    np.testing.assert_allclose(S, np.swapaxes(S, -1, -2), rtol=0, atol=1e-12 * np.abs(S).max())
    assert np.all(np.linalg.eigvalsh(S) > 0)


def _np_logpdf(x, mean, cov):
    """log N(x_i | mean, cov) from the formula. x: [n, D] -> [n]."""
    d = x - mean
    _, logdet = np.linalg.slogdet(cov)
    return -0.5 * np.einsum("nd,nd->n", d, np.linalg.solve(cov, d.T).T) - 0.5 * (logdet + len(mean) * np.log(2 * np.pi))


def _reference(X, U, mask, gmm, cfg, block=None):
    """Float64 NumPy/SciPy reference written from the formulas, looping over t. block: fit
    only x_{t+1}[:block], the rest shifts exactly (niw.expand_history)."""
    w_all = np.asarray(mask, float)
    keep = w_all > 0
    X, U, w = np.asarray(X)[keep], np.asarray(U)[keep], w_all[keep]
    dx, du = X.shape[-1], U.shape[-1]
    p = dx + du
    T = U.shape[1]
    Z = np.concatenate([X[:, :-1], U, X[:, 1:, :block]], axis=-1)
    D = Z.shape[-1]
    pts, pw = Z.reshape(-1, D), np.repeat(w, T)
    mean = np.average(pts, axis=0, weights=pw)
    var = np.average((pts - mean) ** 2, axis=0, weights=pw)
    s2 = np.where(var <= (1e-10 * np.maximum(np.abs(mean), 1.0)) ** 2, 1.0, var)
    ridge = cfg.sigma_ridge * s2
    pi, means, covs = (np.asarray(a) for a in (gmm.weights, gmm.means, gmm.covs))
    live = pi > 0
    W = w.sum()
    F, f, S = [], [], []
    for t in range(T):
        Zt = Z[:, t]
        logN = np.stack([_np_logpdf(Zt, means[k], covs[k]) for k in range(len(pi))], 1)
        if cfg.prior_weighting == "paper":
            lw = w @ logN
        else:
            with np.errstate(divide="ignore"):
                logp = logN + np.log(pi)
            logr = logp - logsumexp(logp, axis=1, keepdims=True)
            lw = logsumexp(logr + np.log(w)[:, None], axis=0)
        lw = np.where(live, lw, -np.inf)
        wk = np.exp(lw - logsumexp(lw))
        mu0 = wk @ means
        Sig = sum(wk[k] * covs[k] for k in range(len(pi)))
        if cfg.prior_weighting == "responsibility":
            Sig = Sig + sum(wk[k] * np.outer(means[k] - mu0, means[k] - mu0) for k in range(len(pi)))
        Phi = cfg.n0 * Sig
        mu_hat = np.average(Zt, axis=0, weights=w)
        d = Zt - mu_hat
        Sig_hat = (w[:, None] * d).T @ d / W
        e = mu_hat - mu0
        mu = mu_hat if cfg.mean == "empirical" else (cfg.m * mu0 + W * mu_hat) / (cfg.m + W)
        Sigma = (Phi + W * Sig_hat + W * cfg.m / (W + cfg.m) * np.outer(e, e)) / (W + cfg.n0) + np.diag(ridge)
        Ft = np.linalg.solve(Sigma[:p, :p], Sigma[:p, p:]).T
        F.append(Ft)
        f.append(mu[p:] - Ft @ mu[:p])
        S.append(Sigma[p:, p:] - Ft @ Sigma[:p, p:])
    x0m = np.average(X[:, 0], axis=0, weights=w)
    d0 = X[:, 0] - x0m
    x0c = (w[:, None] * d0).T @ d0 / W + np.diag(ridge[:dx])
    F, f, S = np.stack(F), np.stack(f), np.stack(S)
    if block is not None and block < dx:  # x_{t+1}[block:] = x_t[:dx - block], no noise
        k = block
        shift = np.zeros((T, dx - k, p))
        shift[:, np.arange(dx - k), np.arange(dx - k)] = 1.0
        F = np.concatenate([F, shift], axis=1)
        f = np.concatenate([f, np.zeros((T, dx - k))], axis=1)
        S_full = np.zeros((T, dx, dx))
        S_full[:, :k, :k] = S
        S = S_full
    return F, f, S, x0m, x0c


@pytest.fixture(scope="module")
def small_problem():
    rng = np.random.default_rng(0)
    T, dx, du, M = 10, 3, 2, 12
    A, B, c = _random_system(rng, T, dx, du)
    X, U = _rollouts(rng, A, B, c, M, np.zeros(dx), 1.0, 0.1)
    units = np.array([1.0, 200.0, 0.1])  # grams beside radians
    X = X * units
    mask = np.ones(M, bool)
    mask[2] = False
    X[2] = np.nan  # garbage in the masked rollout
    U[2] = 1e30
    return X, U, mask


@pytest.mark.parametrize("weighting,mean", [("paper", "posterior"), ("responsibility", "posterior"),
                                            ("paper", "empirical")])
def test_niw_fit_equals_numpy_reference(small_problem, weighting, mean):
    X, U, mask = small_problem
    cfg = dataclasses.replace(SMALL, prior_weighting=weighting, m=0.7, n0=1.3, mean=mean)
    gmm, *_ = prior_gmm(X, U, mask, jax.random.key(1), config=cfg)
    assert np.count_nonzero(np.asarray(gmm.weights)) == 3
    dyn = fit_from_gmm(X, U, mask, gmm, config=cfg)
    ref = _reference(X, U, mask, gmm, cfg)
    for got, want in zip((dyn.F, dyn.f, dyn.Sigma, dyn.x0_mean, dyn.x0_cov), ref):
        np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-8 * np.abs(want).max())
    _assert_sym_pd(dyn.Sigma)
    if mean == "empirical":  # the model passes through the samples' mean at every t
        Z = np.concatenate([X[mask, :-1], U[mask], X[mask, 1:]], -1)
        zbar = Z.mean(0)
        np.testing.assert_allclose(np.einsum("tij,tj->ti", dyn.F, zbar[:, :-3]) + dyn.f, zbar[:, -3:],
                                   rtol=1e-9, atol=1e-9 * np.abs(zbar).max())
    # The end-to-end fit is the prior mixture followed by the NIW fits.
    whole = fit_one(X, U, mask, jax.random.key(1), config=cfg)
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(dyn)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max())


def test_niw_jit_equals_eager_and_shapes(small_problem):
    X, U, mask = small_problem
    gmm, *_ = prior_gmm(X, U, mask, jax.random.key(1), config=SMALL)
    dyn = fit_from_gmm(X, U, mask, gmm, config=SMALL)
    with jax.disable_jit():
        eager = fit_dynamics_from_gmm(X, U, mask, gmm, SMALL)
    T, dx, du = U.shape[1], X.shape[2], U.shape[2]
    assert isinstance(dyn, LinearGaussianDynamics)
    assert (dyn.T, dyn.dx, dyn.du) == (T, dx, du)
    shapes = [(T, dx, dx + du), (T, dx), (T, dx, dx), (dx,), (dx, dx)]
    for leaf, shape, e in zip((dyn.F, dyn.f, dyn.Sigma, dyn.x0_mean, dyn.x0_cov), shapes, jax.tree.leaves(eager)):
        assert leaf.shape == shape and leaf.dtype == jnp.float64
        np.testing.assert_allclose(leaf, e, rtol=1e-10, atol=1e-10 * np.abs(e).max())


def test_many_samples_recover_time_varying_system():
    rng = np.random.default_rng(2)
    T, dx, du, M, noise = 4, 3, 2, 300, 0.01
    A, B, c = _random_system(rng, T, dx, du)
    X, U = _rollouts(rng, A, B, c, M, np.ones(dx), 1.0, noise)
    dyn = fit_one(X, U, np.ones(M), jax.random.key(3), config=DynamicsConfig())
    np.testing.assert_allclose(dyn.F, np.concatenate([A, B], axis=-1), atol=0.01)
    np.testing.assert_allclose(dyn.f, c, atol=0.02)
    # Residual covariance: the noise's, up to sampling error.
    np.testing.assert_allclose(dyn.Sigma, np.broadcast_to(noise**2 * np.eye(dx), dyn.Sigma.shape), atol=0.3 * noise**2)
    _assert_sym_pd(dyn.Sigma)
    np.testing.assert_allclose(dyn.x0_mean, np.ones(dx), atol=0.2)


def test_one_rollout_gives_no_nan_and_leans_on_the_prior():
    rng = np.random.default_rng(4)
    T, dx, du = 60, 2, 1
    A = np.array([[0.9, 0.2], [-0.1, 0.8]])
    B = np.array([[0.5], [1.0]])
    As, Bs, cs = np.broadcast_to(A, (T, 2, 2)), np.broadcast_to(B, (T, 2, 1)), np.zeros((T, 2))
    X, U = _rollouts(rng, As, Bs, cs, 3, np.zeros(dx), 1.0, 1e-3)
    mask = np.array([True, False, False])  # a buffer of 3 with one rollout collected
    cfg = DynamicsConfig()  # 60 points < 2 x 40: one global Gaussian prior over all t
    dyn = fit_one(X, U, mask, jax.random.key(5), config=cfg)
    for leaf in jax.tree.leaves(dyn):
        assert np.all(np.isfinite(leaf))
    _assert_sym_pd(dyn.Sigma)
    _assert_sym_pd(dyn.x0_cov)
    # One sample per timestep cannot fix a 2x3 F_t; the prior pooled over t can.
    np.testing.assert_allclose(dyn.F, np.broadcast_to(np.c_[A, B], dyn.F.shape), atol=0.05)
    np.testing.assert_allclose(dyn.x0_mean, X[0, 0], rtol=1e-12)
    weak = fit_one(X, U, mask, jax.random.key(5), config=dataclasses.replace(cfg, m=1e-8, n0=1e-8))
    assert np.all(np.isfinite(weak.F))
    assert np.abs(weak.F - np.c_[A, B]).max() > 0.2  # without the prior, F_t is not recovered


def test_per_timestep_prior_follows_the_right_component():
    # System 1 for t < T/2, system 2 after. Their controls live around +5 and -5
    # (x' = A_i x + B_i (u - u_i)), so the points separate in [x, u, x'] space with
    # no transient in x at the switch.
    rng = np.random.default_rng(6)
    T, dx, du, M = 24, 2, 1, 20
    A1, A2 = np.array([[0.8, 0.1], [0.0, 0.7]]), np.array([[0.6, -0.2], [0.3, 0.5]])
    B1, B2 = np.array([[0.5], [0.2]]), np.array([[-0.3], [0.6]])
    u1, u2 = 5.0, -5.0
    first_half = np.arange(T) < T // 2
    As = np.where(first_half[:, None, None], A1, A2)
    Bs = np.where(first_half[:, None, None], B1, B2)
    cs = np.where(first_half[:, None], -B1[:, 0] * u1, -B2[:, 0] * u2)
    X, U = _rollouts(rng, As, Bs, cs, M, np.zeros(dx), 1.0, 0.05, u_std=0.5)
    U = U + np.where(first_half, u1, u2)[None, :, None]
    mask = np.ones(M)
    cfg = DynamicsConfig(num_components=2, em_iters=30, min_samples_per_component=0.0)
    gmm, *_ = prior_gmm(X, U, mask, jax.random.key(7), config=cfg)
    first = int(np.argmin(np.abs(np.asarray(gmm.means)[:, dx] - u1)))
    assert abs(float(gmm.means[1 - first, dx]) - u2) < 0.5
    Z = np.asarray(transition_points(jnp.asarray(X), jnp.asarray(U)))
    lw = jax.jit(jax.vmap(lambda Zt: prior_log_weights(gmm, Zt, jnp.asarray(mask), cfg), in_axes=1))(Z)
    wk = np.exp(np.asarray(lw))
    np.testing.assert_allclose(wk.sum(1), 1.0, rtol=1e-12)
    assert np.all(wk[first_half, first] > 0.99) and np.all(wk[~first_half, 1 - first] > 0.99)

    def prior_F(Zt):
        pr = timestep_prior(gmm, Zt, jnp.asarray(mask), cfg)
        return condition_on_xu(pr.mu0, pr.Phi / pr.n0, dx + du)[0]

    # The prior alone (no per-timestep data) already carries the right linear system.
    Fp = np.asarray(jax.jit(jax.vmap(prior_F, in_axes=1))(Z))
    np.testing.assert_allclose(Fp, np.where(first_half[:, None, None], np.c_[A1, B1], np.c_[A2, B2]), atol=0.05)


@pytest.fixture(scope="module")
def conditions():
    rng = np.random.default_rng(8)
    N, M, T, dx, du = 3, 5, 8, 2, 1
    Xs, Us = [], []
    for _ in range(N):
        A, B, c = _random_system(rng, T, dx, du)
        X, U = _rollouts(rng, A, B, c, M, rng.normal(size=dx), 0.5, 0.05)
        Xs.append(X)
        Us.append(U)
    mask = np.ones((N, M), bool)
    mask[0, 3:] = False
    mask[2, 1:] = False  # one valid rollout
    return np.stack(Xs), np.stack(Us), mask


@pytest.mark.parametrize("shared", [False, True])
def test_fit_all_equals_loop_over_conditions(conditions, shared):
    X, U, mask = conditions
    cfg = DynamicsConfig(num_components=2, em_iters=10, min_samples_per_component=0.0, shared_prior=shared)
    key = jax.random.key(9)
    dyn = fit_all(X, U, mask, key, config=cfg)
    N, M, T, dx = X.shape[0], X.shape[1], U.shape[2], X.shape[3]
    assert dyn.F.shape == (N, T, dx, dx + U.shape[3]) and dyn.x0_cov.shape == (N, dx, dx)
    if shared:
        Z = jax.vmap(transition_points)(jnp.asarray(X), jnp.asarray(U))
        pts = Z.reshape(-1, Z.shape[-1])
        pw = jnp.repeat(jnp.asarray(mask, jnp.float64).reshape(-1), T)
        gmm, *_ = jax.jit(fit_gmm_on_points, static_argnames="config")(pts, pw, key, config=cfg)
        loop = [fit_from_gmm(X[i], U[i], mask[i], gmm, config=cfg) for i in range(N)]
    else:
        keys = jax.random.split(key, N)
        loop = [fit_one(X[i], U[i], mask[i], keys[i], config=cfg) for i in range(N)]
    for i, one in enumerate(loop):
        for a, b in zip(jax.tree.leaves(dyn), jax.tree.leaves(one)):
            np.testing.assert_allclose(a[i], b, rtol=1e-9, atol=1e-9 * np.abs(b).max())
        _assert_sym_pd(dyn.Sigma[i])
    assert dyn.status.dtype == jnp.int32 and not np.any(dyn.status)  # niw.STATUS_OK
    for leaf in jax.tree.leaves(dyn.replace(status=None)):
        assert leaf.dtype == jnp.float64 and np.all(np.isfinite(leaf))


def test_masked_rollouts_have_no_influence(conditions):
    X, U, mask = conditions
    X, U, m = X[0].copy(), U[0].copy(), mask[0]
    cfg = DynamicsConfig(num_components=2, em_iters=10, min_samples_per_component=0.0)
    ref = fit_one(X, U, m, jax.random.key(10), config=cfg)
    for fill in (0.0, np.nan, 1e12):
        Xg, Ug = X.copy(), U.copy()
        Xg[~m], Ug[~m] = fill, -fill
        got = fit_one(Xg, Ug, m, jax.random.key(10), config=cfg)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
            np.testing.assert_array_equal(a, b)
    # No valid rollout at all (not a supported input) still gives finite numbers.
    empty = fit_one(X, U, np.zeros_like(m), jax.random.key(10), config=cfg)
    for leaf in jax.tree.leaves(empty):
        assert np.all(np.isfinite(leaf))
    # One component makes the mixture key-free: padded buffer == only the valid rollouts.
    one = dataclasses.replace(cfg, num_components=1)
    padded = fit_one(X, U, m, jax.random.key(11), config=one)
    compact = fit_one(X[m], U[m], np.ones(m.sum(), bool), jax.random.key(12), config=one)
    for a, b in zip(jax.tree.leaves(padded), jax.tree.leaves(compact)):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-11 * np.abs(b).max())


def test_gps_sizes_stay_finite():
    rng = np.random.default_rng(13)
    T, dx, du, M = 50, 16, 1, 3
    A, B, c = _random_system(rng, T, dx, du, scale=0.2)
    X, U = _rollouts(rng, A, B, c, M, np.zeros(dx), 1.0, 0.01)
    X = X * np.r_[np.ones(4), np.full(12, 100.0)]
    for n_valid in (1, 3):
        mask = np.arange(M) < n_valid
        dyn = fit_one(X, U, mask, jax.random.key(14), config=DynamicsConfig(em_iters=20))
        for leaf in jax.tree.leaves(dyn):
            assert np.all(np.isfinite(leaf))
        _assert_sym_pd(dyn.Sigma)
        _assert_sym_pd(dyn.x0_cov)


@pytest.mark.parametrize(
    "field, value",
    [
        ("num_components", 0),
        ("em_iters", 0),
        ("em_iters", 2.0),
        ("gmm_ridge", 0.0),
        ("sigma_ridge", -1.0),
        ("m", 0.0),
        ("n0", float("nan")),
        ("prior_weighting", "matlab"),
        ("mean", "median"),
        ("max_gmm_points", 0),
        ("min_samples_per_component", -1.0),
        ("components_from", -1.0),
        ("shared_prior", 1),
    ],
)
def test_bad_config_raises(field, value):
    with pytest.raises(ValueError, match=field):
        DynamicsConfig(**{field: value})


def test_bad_shapes_raise():
    X, U, mask = np.zeros((4, 6, 3)), np.zeros((4, 5, 1)), np.ones(4)
    key, cfg = jax.random.key(0), DynamicsConfig()
    with pytest.raises(ValueError, match="X"):
        fit_dynamics(X[0], U, mask, key, cfg)
    with pytest.raises(ValueError, match="T"):
        fit_dynamics(X[:, :5], U, mask, key, cfg)
    with pytest.raises(ValueError, match="mask"):
        fit_dynamics(X, U, np.ones(3), key, cfg)
    with pytest.raises(ValueError, match="U"):
        fit_dynamics(X, U[:3], mask, key, cfg)
    with pytest.raises(ValueError, match="X"):
        fit_dynamics_all(X, U, mask, key, cfg)


def test_fit_status_flags_nonfinite_rollouts_and_negative_weights(small_problem):
    """Issue 15: one NaN sample in a weighted rollout makes the fit non-finite and says so
    (status, as iLQG's); garbage in a masked rollout does not; a negative weight is refused
    when the mask is concrete and flagged under jit."""
    from gpsjax.dynamics import niw
    X, U, mask = small_problem  # rollout 2 (masked) holds NaN
    key = jax.random.key(1)
    assert int(fit_one(X, U, mask, key, config=SMALL).status) == niw.STATUS_OK
    Xb = X.copy()
    Xb[0, 4, 1] = np.nan  # one sample of a weighted rollout
    dyn = fit_one(Xb, U, mask, key, config=SMALL)
    assert int(dyn.status) == niw.STATUS_NONFINITE
    assert not np.all(np.isfinite(dyn.F))
    w = mask.astype(float)
    w[0] = -1.0
    with pytest.raises(ValueError, match="negative"):
        fit_dynamics(X, U, w, key, SMALL)
    assert int(fit_one(X, U, w, key, config=SMALL).status) == niw.STATUS_NEGATIVE_WEIGHTS
    all_ = fit_all(np.stack([X, Xb]), np.stack([U, U]), np.stack([mask, mask]), key, config=SMALL)
    assert all_.status.tolist() == [niw.STATUS_OK, niw.STATUS_NONFINITE]


def _stacked(rng, T, k, n, du, M):
    """Rollouts of a random system on s: [k], as history-stacked states x = [s_t, ..., s_{t-n+1}]
    (the first padded with s_0, as gpsjax.history does) -> X: [M, T+1, k n], U: [M, T, du]."""
    A, B, c = _random_system(rng, T + n, k, du)
    S, U = _rollouts(rng, A, B, c, M, np.zeros(k), 1.0, 0.1)
    S = S[:, :T + 1] * np.array([1.0, 50.0][:k] + [1.0] * max(0, k - 2))
    pad = np.concatenate([np.repeat(S[:, :1], n - 1, axis=1), S], axis=1)  # [M, T+n, k]
    X = np.concatenate([pad[:, n - 1 - j:n - 1 - j + T + 1] for j in range(n)], axis=-1)
    return X, U[:, :T]


def test_history_block_fit_equals_numpy_reference():
    """block: only the newest observation's transition is fitted (the NIW posterior over
    [x_t, u_t, s_{t+1}]); the older blocks are the exact shift, with no noise."""
    rng = np.random.default_rng(3)
    k, n, du, T, M = 2, 3, 1, 8, 9
    X, U = _stacked(rng, T, k, n, du, M)
    mask = np.ones(M, bool)
    mask[4] = False
    cfg = dataclasses.replace(SMALL, m=0.5, n0=2.0)
    gmm, *_ = jax.jit(fit_prior_gmm, static_argnames=("config", "block"))(
        X, U, mask, jax.random.key(2), config=cfg, block=k)
    assert gmm.means.shape[-1] == k * n + du + k
    dyn = jax.jit(fit_dynamics_from_gmm, static_argnames=("config", "block"))(X, U, mask, gmm, config=cfg, block=k)
    ref = _reference(X, U, mask, gmm, cfg, block=k)
    for got, want in zip((dyn.F, dyn.f, dyn.Sigma, dyn.x0_mean, dyn.x0_cov), ref):
        np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-8 * np.abs(want).max())
    # the shift rows are exact: on the data the older blocks are predicted without error
    XU = np.concatenate([X[:, :-1], U], -1)
    pred = np.einsum("tij,mtj->mti", np.asarray(dyn.F), XU) + np.asarray(dyn.f)
    np.testing.assert_array_equal(pred[..., k:], X[:, 1:, k:])
    np.testing.assert_array_equal(np.asarray(dyn.Sigma)[:, k:, :], 0.0)
    np.testing.assert_allclose(np.asarray(dyn.F)[:, :k], np.asarray(
        fit_dynamics_from_gmm(X, U, mask, gmm, cfg, block=k).F)[:, :k], rtol=1e-12, atol=1e-12)


def test_history_block_must_divide_dx(small_problem):
    X, U, mask = small_problem
    gmm, *_ = prior_gmm(X, U, mask, jax.random.key(1), config=SMALL)
    with pytest.raises(ValueError, match="block=2"):
        fit_dynamics_from_gmm(X, U, mask, gmm, SMALL, block=2)


def test_components_from_gives_the_first_fit_one_gaussian():
    """DynamicsConfig.components_from reaches the prior's mixture: at components_from points
    one active component; 2 x min_samples_per_component points later, three."""
    rng = np.random.default_rng(21)
    M, T, dx, du = 6, 10, 3, 1
    X, U = rng.normal(size=(M, T + 1, dx)), rng.normal(size=(M, T, du))
    cfg = DynamicsConfig(num_components=4, em_iters=3, min_samples_per_component=10.0, components_from=40.0)
    active = []
    for m in (4, 6):  # 40 and 60 points (T = 10 each)
        mask = (np.arange(M) < m).astype(float)
        gmm, *_ = prior_gmm(X, U, mask, jax.random.key(2), config=cfg)
        active.append(int(np.count_nonzero(np.asarray(gmm.weights))))
    assert active == [1, 3]
