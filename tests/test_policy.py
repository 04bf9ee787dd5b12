"""The gated ReLU policy and its regression (gpsjax.policy), against NumPy references."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gpsjax.control.controller import LinearGaussianController, Trajectory
from gpsjax.policy import (
    PolicyFitConfig,
    draw_samples,
    fit_policy,
    fit_policy_to_controllers,
    init_opt_state,
    init_policy,
    policy_apply,
    policy_linearize,
    regress_policy,
    training_set,
)

# A state box like the rig's augmented state: radians, grams, grams per step, grams.
_LO = np.array([0.0, 0.0, -5.0, 200.0] * 4)
_HI = np.array([np.pi, 300.0, 5.0, 400.0] * 4)

# Compiled once per shape and reused across tests: compiling, not running, is what costs here.
fit_jit = jax.jit(fit_policy, static_argnames="config")
regress_jit = jax.jit(regress_policy, static_argnames="config")
draw_jit = jax.jit(draw_samples, static_argnums=(4, 6))
init_jit = jax.jit(init_policy, static_argnames=("std_floor", "hidden_bias", "kernel_scale", "bias_init"))
SMALL = PolicyFitConfig(num_steps=10, samples_per_point=3, batch_size=None)
MINI_PREC = dataclasses.replace(SMALL, use_precision=True, batch_size=7)
LINEAR = PolicyFitConfig(num_steps=2000, learning_rate=1e-2, samples_per_point=50, sample_scale=0.2)


def np_policy(params, x):
    """Independent float64 reference of the paper's network on raw x: [..., dx]."""
    p = jax.tree_util.tree_map(np.asarray, params.net)["params"]
    z = (x - np.asarray(params.x_mean)) / np.asarray(params.x_std)
    a = z @ p["hidden"]["kernel"] + (p["hidden"]["bias"] if "bias" in p["hidden"] else 0.0)
    y = (np.maximum(a, 0.0) * z) @ p["out"]["kernel"] + p["out"]["bias"]
    return np.asarray(params.u_mean) + np.asarray(params.u_std) * y


def perturbed(params, rng, scale=0.5):
    """Params with every weight moved by N(0, scale^2), so kinks and gates are all engaged."""
    net = jax.tree_util.tree_map(lambda a: a + scale * rng.normal(size=a.shape), params.net)
    return params.replace(net=net)


def linear_task(rng, N, T, dx=16, du=1):
    """Trajectory points in the state box and one global linear controller u = a + B x."""
    X_hat = rng.uniform(_LO[:dx], _HI[:dx], (N, T, dx))
    B = rng.normal(size=(du, dx)) / (_HI[:dx] - _LO[:dx])
    a = rng.normal(size=du)
    U_hat = a + X_hat @ B.T
    K = np.broadcast_to(B, (N, T, du, dx)).copy()
    return X_hat, U_hat, K, a, B


def rel_err(pred, true):
    """RMS error relative to the labels' spread (not their magnitude)."""
    return float(np.sqrt(np.mean((np.asarray(pred) - true) ** 2) / np.var(true)))


# ---------------------------------------------------------------- the network


def test_architecture_is_the_papers_for_dx16():
    rng = np.random.default_rng(0)
    X, U = rng.uniform(_LO, _HI, (50, 16)), rng.normal(size=(50, 1))
    params = init_jit(jax.random.key(0), X, U)
    shapes = jax.tree_util.tree_map(lambda a: a.shape, params.net)
    assert shapes == {
        "params": {
            "hidden": {"kernel": (16, 16), "bias": (16,)},
            "out": {"kernel": (16, 1), "bias": (1,)},
        }
    }
    assert all(a.dtype == jnp.float64 for a in jax.tree_util.tree_leaves(params))
    assert (params.dx, params.du) == (16, 1)
    # hidden units all on at init (bias 1, small weights) on the normalized data
    p = params.net["params"]["hidden"]
    z = (X - np.asarray(params.x_mean)) / np.asarray(params.x_std)
    assert np.all(z @ np.asarray(p["kernel"]) + np.asarray(p["bias"]) > 0)


def test_normalization_from_data_with_floor():
    rng = np.random.default_rng(1)
    X = rng.uniform(_LO[:5], _HI[:5], (2, 3, 5))
    X[..., 2] = 3.0  # an entry that never varies
    U = 0.3 * rng.normal(size=(2, 3, 1))
    params = init_jit(jax.random.key(1), X, U, std_floor=1e-2)
    Xf, Uf = X.reshape(-1, 5), U.reshape(-1, 1)
    np.testing.assert_allclose(params.x_mean, Xf.mean(0), rtol=1e-12)
    np.testing.assert_allclose(params.x_std, np.maximum(Xf.std(0), 1e-2), rtol=1e-12)
    np.testing.assert_allclose(params.u_mean, Uf.mean(0), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(params.u_std, Uf.std(0), rtol=1e-12)
    assert float(params.x_std[2]) == 1e-2
    assert np.all(np.isfinite(np.asarray(policy_apply(params, Xf))))


@pytest.mark.parametrize("hidden_bias", [True, False])
def test_policy_apply_matches_numpy_reference(hidden_bias):
    rng = np.random.default_rng(2)
    dx, du = 6, 2
    X, U = rng.uniform(_LO[:dx], _HI[:dx], (40, dx)), rng.normal(size=(40, du))
    params = perturbed(init_jit(jax.random.key(2), X, U, hidden_bias=hidden_bias), rng)
    x = rng.uniform(_LO[:dx], _HI[:dx], (30, dx))
    ref = np_policy(params, x)
    np.testing.assert_allclose(jax.vmap(policy_apply, (None, 0))(params, x), ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(policy_apply(params, x), ref, rtol=1e-12, atol=1e-12)  # batch axis
    np.testing.assert_allclose(jax.jit(policy_apply)(params, x[0]), ref[0], rtol=1e-12, atol=1e-12)
    # some hidden units are off somewhere, so the reference exercised the ReLU
    p = params.net["params"]["hidden"]
    z = (x - np.asarray(params.x_mean)) / np.asarray(params.x_std)
    a = z @ np.asarray(p["kernel"]) + (np.asarray(p["bias"]) if hidden_bias else 0.0)
    assert 0.1 < np.mean(a > 0) < 0.9
    if not hidden_bias:
        # as printed in the paper: y - b2 is positively homogeneous of degree 2 in z
        assert "bias" not in params.net["params"]["hidden"]
        x2 = np.asarray(params.x_mean) + 2.0 * (x - np.asarray(params.x_mean))
        y = (np.asarray(policy_apply(params, x)) - np.asarray(params.u_mean)) / np.asarray(params.u_std)
        y2 = (np.asarray(policy_apply(params, x2)) - np.asarray(params.u_mean)) / np.asarray(params.u_std)
        b2 = np.asarray(params.net["params"]["out"]["bias"])
        np.testing.assert_allclose(y2 - b2, 4.0 * (y - b2), rtol=1e-10, atol=1e-10)


def test_policy_linearize_matches_analytic_jacobian():
    rng = np.random.default_rng(3)
    dx, du = 5, 2
    X, U = rng.uniform(_LO[:dx], _HI[:dx], (40, dx)), rng.normal(size=(40, du))
    params = perturbed(init_jit(jax.random.key(3), X, U), rng)
    x = rng.uniform(_LO[:dx], _HI[:dx], (7, dx))
    u, J = jax.jit(jax.vmap(policy_linearize, (None, 0)))(params, x)
    p = jax.tree_util.tree_map(np.asarray, params.net)["params"]
    W1, b1, W2 = p["hidden"]["kernel"], p["hidden"]["bias"], p["out"]["kernel"]
    xs, us = np.asarray(params.x_std), np.asarray(params.u_std)
    for i in range(len(x)):
        z = (x[i] - np.asarray(params.x_mean)) / xs
        a = z @ W1 + b1
        # d(h * z)/dz = diag(h) + diag(z) diag(relu'(a)) W1^T
        dg = np.diag(np.maximum(a, 0)) + np.diag(z * (a > 0)) @ W1.T
        J_ref = us[:, None] * (W2.T @ dg) / xs[None, :]
        np.testing.assert_allclose(J[i], J_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(u, np_policy(params, x), rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------- the samples


@pytest.mark.parametrize("noise_dtype", ["float64", "float32"])
def test_draw_samples_mean_covariance_and_exact_labels(noise_dtype):
    """In either noise precision: float64 points, the labels exactly the local controller's,
    the standardized residuals N(0, I) and independent between (n, t)."""
    rng = np.random.default_rng(4)
    N, T, dx, du, S = 2, 3, 3, 2, 20000
    X_hat = rng.uniform(_LO[:dx], _HI[:dx], (N, T, dx))
    U_hat = rng.normal(size=(N, T, du))
    K = rng.normal(size=(N, T, du, dx))
    scale = np.array([0.01, 1.0, 30.0])  # radians, grams: very different units
    x, u = draw_jit(jax.random.key(4), X_hat, U_hat, K, S, scale, noise_dtype)
    assert x.dtype == u.dtype == jnp.float64
    assert x.shape == (N, T, S, dx) and u.shape == (N, T, S, du)
    x, u = np.asarray(x), np.asarray(u)
    # labels: exactly the local controller (up to float64 rounding)
    ref = U_hat[:, :, None] + np.einsum("ntij,ntsj->ntsi", K, x - X_hat[:, :, None])
    np.testing.assert_allclose(u, ref, rtol=1e-12, atol=1e-12)
    # standardized residuals ~ N(0, I) at every (n, t). 5 sigma tolerances: the sample
    # mean has std 1/sqrt(S); a sample covariance entry has std sqrt(2/S) (diagonal) or
    # sqrt(1/S) (off-diagonal) for Gaussian data.
    eps = (x - X_hat[:, :, None]) / scale
    mean = eps.mean(axis=2)
    assert np.all(np.abs(mean) < 5 / np.sqrt(S))
    C = np.einsum("ntsi,ntsj->ntij", eps - mean[:, :, None], eps - mean[:, :, None]) / (S - 1)
    assert np.all(np.abs(C - np.eye(dx)) < 5 * np.sqrt(2 / S))
    # different (n, t) draw independent noise
    cross = np.einsum("si,sj->ij", eps[0, 0], eps[1, 2]) / S
    assert np.all(np.abs(cross) < 5 / np.sqrt(S))


def test_training_set_holds_trajectory_points_and_scaled_samples():
    rng = np.random.default_rng(5)
    N, T, dx, du, S = 2, 4, 4, 1, 500
    X_hat, U_hat, K, _, _ = linear_task(rng, N, T, dx, du)
    params = init_jit(jax.random.key(5), X_hat, U_hat)
    cfg = PolicyFitConfig(samples_per_point=S, sample_scale=0.05)
    x, u, W = jax.jit(training_set, static_argnames="config")(params, X_hat, U_hat, K, jax.random.key(6), config=cfg)
    assert W is None and x.shape == (N * T * (S + 1), dx) and u.shape == (N * T * (S + 1), du)
    x, u = np.asarray(x).reshape(N, T, S + 1, dx), np.asarray(u).reshape(N, T, S + 1, du)
    np.testing.assert_array_equal(x[:, :, 0], X_hat)
    np.testing.assert_array_equal(u[:, :, 0], U_hat)
    eps = (x[:, :, 1:] - X_hat[:, :, None]) / (0.05 * np.asarray(params.x_std))
    sd = eps.reshape(-1, dx).std(axis=0)
    # std of a sample std of n Gaussian draws ~ 1/sqrt(2 n)
    assert np.all(np.abs(sd - 1) < 5 / np.sqrt(2 * N * T * S))


# ---------------------------------------------------------------- the fit


def test_fit_recovers_a_linear_controller_on_held_out_samples():
    rng = np.random.default_rng(6)
    N, T = 3, 8
    X_hat, U_hat, K, a, B = linear_task(rng, N, T)
    cfg = LINEAR
    params = init_jit(jax.random.key(6), X_hat, U_hat)
    params, _, m = fit_jit(params, init_opt_state(params, cfg), X_hat, U_hat, K, jax.random.key(7), cfg)
    # held out: fresh samples, labelled by the true controller, drawn in NumPy
    xs = X_hat[:, :, None] + cfg.sample_scale * np.asarray(params.x_std) * rng.normal(size=(N, T, 20, 16))
    xs = xs.reshape(-1, 16)
    us = a + xs @ B.T
    err = rel_err(policy_apply(params, xs), us)
    assert err < 0.01, err
    assert float(m["final_loss"]) < 1e-3 * float(m["initial_loss"])
    assert m["loss"].shape == (cfg.num_steps,)


def test_fit_recovers_a_random_gated_relu_teacher():
    rng = np.random.default_rng(7)
    P, dx, du = 2000, 16, 1
    X, Xv = rng.uniform(_LO, _HI, (P, dx)), rng.uniform(_LO, _HI, (1000, dx))
    teacher = init_jit(jax.random.key(70), X, np.zeros((P, du)), kernel_scale=1.0, bias_init=0.0)
    net = jax.tree_util.tree_map(lambda a: a, teacher.net)
    net["params"]["hidden"]["bias"] = jnp.asarray(0.5 + 0.5 * rng.normal(size=dx))  # kinks inside the data
    teacher = teacher.replace(net=net, u_std=jnp.ones(du))
    U, Uv = np_policy(teacher, X), np_policy(teacher, Xv)
    cfg = PolicyFitConfig(num_steps=2000, learning_rate=1e-2)
    student = init_jit(jax.random.key(71), X, U)
    student, _, _ = regress_jit(student, init_opt_state(student, cfg), X, U, jax.random.key(72), cfg)
    err = rel_err(policy_apply(student, Xv), Uv)
    # the teacher is far from linear: the best linear fit misses most of its variance
    A = np.c_[X, np.ones(P)]
    lin = rel_err(np.c_[Xv, np.ones(len(Xv))] @ np.linalg.lstsq(A, U, rcond=None)[0], Uv)
    assert lin > 0.3, lin
    assert err < 0.1 and err < 0.1 * lin, (err, lin)


def test_warm_start_starts_at_the_low_loss():
    rng = np.random.default_rng(8)
    X_hat, U_hat, K, _, _ = linear_task(rng, 3, 8)
    cfg = LINEAR
    params = init_jit(jax.random.key(8), X_hat, U_hat)
    opt0 = init_opt_state(params, cfg)
    p1, s1, m1 = fit_jit(params, opt0, X_hat, U_hat, K, jax.random.key(9), cfg)
    p2, s2, m2 = fit_jit(p1, s1, X_hat, U_hat, K, jax.random.key(10), cfg)  # fresh samples
    l0, l1 = float(m1["loss"][0]), float(m1["final_loss"])
    assert l1 < 1e-3 * l0
    assert float(m2["loss"][0]) < 2.0 * l1  # new samples, same controller: still low
    assert float(m2["final_loss"]) <= float(m2["loss"][0])
    # the optimizer state went on counting from the first fit
    counts = [int(c) for c in jax.tree_util.tree_leaves(s2) if jnp.ndim(c) == 0 and c.dtype == jnp.int32]
    assert counts == [2 * cfg.num_steps]
    # the normalization is never trained
    for name in ("x_mean", "x_std", "u_mean", "u_std"):
        np.testing.assert_array_equal(getattr(p2, name), getattr(params, name))
    assert jax.tree_util.tree_structure(s2) == jax.tree_util.tree_structure(opt0)


def _small_problem(seed, du=1, dx=5):
    rng = np.random.default_rng(seed)
    N, T = 2, 3
    X_hat = rng.uniform(_LO[:dx], _HI[:dx], (N, T, dx))
    U_hat = rng.normal(size=(N, T, du))
    K = rng.normal(size=(N, T, du, dx)) / (_HI[:dx] - _LO[:dx])
    A = rng.normal(size=(N, T, du, du))
    prec = np.einsum("ntij,ntkj->ntik", A, A) + 0.5 * np.eye(du)
    return X_hat, U_hat, K, prec


@pytest.mark.parametrize("cfg", [SMALL, MINI_PREC], ids=["full-batch", "minibatch-weighted"])
def test_fit_metrics_match_numpy_reference(cfg):
    X_hat, U_hat, K, prec = _small_problem(9)
    rng = np.random.default_rng(10)
    params = perturbed(init_jit(jax.random.key(9), X_hat, U_hat), rng, 0.2)
    p1, _, m = fit_jit(params, init_opt_state(params, cfg), X_hat, U_hat, K, jax.random.key(11), cfg, prec)
    # rebuild the same training set from the same key split, then the losses from the formulas
    k_samples, _ = jax.random.split(jax.random.key(11))
    xs, us = draw_jit(k_samples, X_hat, U_hat, K, cfg.samples_per_point, cfg.sample_scale * params.x_std,
                      cfg.sample_dtype)
    x = np.concatenate([X_hat[:, :, None], np.asarray(xs)], axis=2)
    u = np.concatenate([U_hat[:, :, None], np.asarray(us)], axis=2)
    u_std = np.asarray(params.u_std)

    def loss(p):
        e = np_policy(p, x) - u  # raw units, [N, T, S+1, du]
        if cfg.use_precision:  # precision scaled to normalized units, then to mean trace du
            M = u_std[:, None] * prec * u_std[None, :]
            c = np.mean(np.trace(M, axis1=-2, axis2=-1)) / M.shape[-1]
            return np.mean(np.einsum("ntsi,ntij,ntsj->nts", e, prec, e)) / c
        return np.mean(np.sum((e / u_std) ** 2, axis=-1))

    np.testing.assert_allclose(m["initial_loss"], loss(params), rtol=1e-10)
    if cfg.batch_size is None:
        np.testing.assert_allclose(m["loss"][0], loss(params), rtol=1e-10)
    np.testing.assert_allclose(m["final_loss"], loss(p1), rtol=1e-10)
    np.testing.assert_allclose(m["mse"], np.mean((np_policy(p1, x) - u) ** 2), rtol=1e-10)
    assert loss(p1) < loss(params)


def test_regress_with_matrix_weights_matches_numpy_reference():
    rng = np.random.default_rng(20)
    P, dx, du = 30, 5, 2
    x, u = rng.uniform(_LO[:dx], _HI[:dx], (P, dx)), rng.normal(size=(P, du))
    A = rng.normal(size=(P, du, du))
    W = np.einsum("pij,pkj->pik", A, A) + 0.1 * np.eye(du)  # full, off-diagonal weights
    params = perturbed(init_jit(jax.random.key(20), x, u), rng, 0.2)
    p1, _, m = regress_jit(params, init_opt_state(params, SMALL), x, u, jax.random.key(21), SMALL, W)

    def loss(p):
        e = (np_policy(p, x) - u) / np.asarray(params.u_std)
        return np.mean(np.einsum("pi,pij,pj->p", e, W, e))

    np.testing.assert_allclose(m["initial_loss"], loss(params), rtol=1e-10)
    np.testing.assert_allclose(m["loss"][0], loss(params), rtol=1e-10)
    np.testing.assert_allclose(m["final_loss"], loss(p1), rtol=1e-10)
    assert loss(p1) < loss(params)


def test_precision_weighting_gives_the_weighted_mean():
    # Two conditions at the same states ask for constant controls +1 and -1 with
    # precisions 9 and 1: the weighted least-squares policy outputs 0.8 there (unweighted: 0).
    # (No samples: samples would put the two conditions at slightly different states.)
    rng = np.random.default_rng(12)
    T, dx = 3, 5
    X1 = rng.uniform(_LO[:dx], _HI[:dx], (1, T, dx))
    X_hat = np.concatenate([X1, X1])
    U_hat = np.concatenate([np.ones((1, T, 1)), -np.ones((1, T, 1))])
    K = np.zeros((2, T, 1, dx))
    prec = np.concatenate([9 * np.ones((1, T, 1, 1)), np.ones((1, T, 1, 1))])
    params = init_jit(jax.random.key(12), X_hat, U_hat)
    cfg = PolicyFitConfig(num_steps=500, samples_per_point=0, use_precision=True)
    p, _, _ = fit_jit(params, init_opt_state(params, cfg), X_hat, U_hat, K, jax.random.key(13), cfg, prec)
    np.testing.assert_allclose(policy_apply(p, X1[0]), 0.8, atol=0.02)


@pytest.mark.parametrize("sample_dtype,rtol", [("float64", 1e-10), ("float32", 1e-6)])
def test_jit_equals_eager(sample_dtype, rtol):
    """The fit jitted and eager agree. With float32 noise only to float32's precision: a
    fused float32 inverse erf may round a sample's noise differently by an ulp (1e-7)."""
    cfg = dataclasses.replace(MINI_PREC, sample_dtype=sample_dtype)  # minibatches and weights
    X_hat, U_hat, K, prec = _small_problem(14)
    params = init_jit(jax.random.key(14), X_hat, U_hat)
    args = (params, init_opt_state(params, cfg), X_hat, U_hat, K, jax.random.key(15), cfg, prec)
    out_jit = fit_jit(*args)
    with jax.disable_jit():
        out_eager = fit_policy(*args)
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=rtol, atol=1e-12), out_jit, out_eager)
    assert float(out_jit[2]["final_loss"]) < float(out_jit[2]["initial_loss"])


@pytest.mark.parametrize("base", [SMALL, MINI_PREC], ids=["full-batch", "minibatch-weighted"])
def test_float32_steps_follow_float64_steps(base):
    """step_dtype="float32": the same fit as float64 steps to float32's precision, on the same
    training set (the draws stay float64); the network and the optimizer state come back in
    float64, and the full-batch losses are float32 evaluations returned in float64 (the initial
    one to float32's rounding). The float64 fit has no float32 value anywhere in its program."""
    X_hat, U_hat, K, prec = _small_problem(16)
    params = perturbed(init_jit(jax.random.key(16), X_hat, U_hat), np.random.default_rng(16), 0.2)
    out = {}
    for dtype in ("float64", "float32"):
        cfg = dataclasses.replace(base, step_dtype=dtype)
        args = (params, init_opt_state(params, cfg), X_hat, U_hat, K, jax.random.key(17), cfg, prec)
        out[dtype] = fit_jit(*args)
        jaxpr = str(jax.make_jaxpr(fit_policy, static_argnums=6)(*args))
        assert ("f32[" in jaxpr) == (dtype == "float32")
    (p64, s64, m64), (p32, s32, m32) = out["float64"], out["float32"]
    assert m32["loss"].dtype == jnp.float32 and m64["loss"].dtype == jnp.float64
    for a, b in zip(jax.tree.leaves((p32, s32)), jax.tree.leaves((p64, s64))):
        assert a.dtype == b.dtype
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-6)
    assert m32["initial_loss"].dtype == m32["final_loss"].dtype == m32["mse"].dtype == jnp.float64
    np.testing.assert_allclose(m32["initial_loss"], m64["initial_loss"], rtol=1e-6)
    assert float(m32["initial_loss"]) != float(m64["initial_loss"])  # a float32 evaluation
    np.testing.assert_allclose(m32["final_loss"], m64["final_loss"], rtol=1e-5)
    np.testing.assert_allclose(m32["loss"], m64["loss"], rtol=1e-5)
    assert np.max(np.abs(np.asarray(p32.net["params"]["out"]["kernel"]) - np.asarray(p64.net["params"]["out"]["kernel"]))) > 0


def test_fit_to_controllers_is_fit_policy_on_their_arrays():
    X_hat, U_hat, K, prec = _small_problem(22)
    X_end = np.random.default_rng(23).normal(size=(X_hat.shape[0], 1, X_hat.shape[2]))
    traj = Trajectory(X=np.concatenate([X_hat, X_end], axis=1), U=U_hat)
    cov = np.linalg.inv(prec)
    ctrl = LinearGaussianController(
        K=K, k=U_hat - np.einsum("ntux,ntx->ntu", K, X_hat), cov=cov, chol_cov=np.linalg.cholesky(cov), inv_cov=prec
    )
    params = init_jit(jax.random.key(22), X_hat, U_hat)
    opt = init_opt_state(params, MINI_PREC)
    a = jax.jit(fit_policy_to_controllers, static_argnames="config")(
        params, opt, traj, ctrl, jax.random.key(24), config=MINI_PREC
    )
    b = fit_jit(params, opt, X_hat, U_hat, K, jax.random.key(24), MINI_PREC, prec)
    jax.tree_util.tree_map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-14), a, b)
    with pytest.raises(ValueError, match="T\\+1"):
        fit_policy_to_controllers(params, opt, Trajectory(X=X_hat, U=U_hat), ctrl, jax.random.key(0), MINI_PREC)


def test_minibatch_of_everything_equals_full_batch():
    X_hat, U_hat, K, _ = _small_problem(16)
    params = init_jit(jax.random.key(16), X_hat, U_hat)
    full = SMALL
    # a batch larger than the data is all of it: each step takes all points, permuted
    mini = dataclasses.replace(full, batch_size=10**6)
    a = fit_jit(params, init_opt_state(params, full), X_hat, U_hat, K, jax.random.key(17), full)
    b = fit_jit(params, init_opt_state(params, mini), X_hat, U_hat, K, jax.random.key(17), mini)
    jax.tree_util.tree_map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12), a, b)


def test_fit_vmapped_over_seeds_equals_loop():
    X_hat, U_hat, K, _ = _small_problem(18)
    cfg = SMALL
    fit_keys = jax.random.split(jax.random.key(18), 3)
    seeds = [init_jit(jax.random.key(180 + i), X_hat, U_hat) for i in range(3)]
    params = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *seeds)
    opt = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[init_opt_state(p, cfg) for p in seeds])
    fit = jax.jit(jax.vmap(fit_policy, in_axes=(0, 0, None, None, None, 0, None)), static_argnums=6)
    batched = fit(params, opt, X_hat, U_hat, K, fit_keys, cfg)
    for i, p_i in enumerate(seeds):
        one = fit_jit(p_i, init_opt_state(p_i, cfg), X_hat, U_hat, K, fit_keys[i], cfg)
        jax.tree_util.tree_map(
            lambda a, b: np.testing.assert_allclose(a[i], b, rtol=1e-9, atol=1e-12), batched, one
        )
    # the seeds really differ
    w = batched[0].net["params"]["out"]["kernel"]
    assert not np.allclose(w[0], w[1])


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "field, value",
    [
        ("num_steps", 0),
        ("num_steps", 2.0),
        ("learning_rate", 0.0),
        ("learning_rate", float("nan")),
        ("samples_per_point", -1),
        ("samples_per_point", True),
        ("sample_scale", -0.1),
        ("sample_scale", float("inf")),
        ("use_precision", 1),
        ("optimizer", "rmsprop"),
        ("batch_size", 0),
    ],
)
def test_bad_config_raises(field, value):
    with pytest.raises(ValueError, match=field):
        PolicyFitConfig(**{field: value})


def test_bad_shapes_raise():
    X_hat, U_hat, K, prec = _small_problem(19)
    params = init_jit(jax.random.key(19), X_hat, U_hat)
    cfg = SMALL
    opt = init_opt_state(params, cfg)
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="K"):
        fit_policy(params, opt, X_hat, U_hat, K[:, :, :, :-1], key, cfg)
    with pytest.raises(ValueError, match="dx"):
        fit_policy(params, opt, X_hat[..., :-1], U_hat, K[..., :-1], key, cfg)
    with pytest.raises(ValueError, match="U_hat"):
        fit_policy(params, opt, X_hat, U_hat[:, :-1], K, key, cfg)
    with pytest.raises(ValueError, match="precision"):
        fit_policy(params, opt, X_hat, U_hat, K, key, dataclasses.replace(cfg, use_precision=True))
    with pytest.raises(ValueError, match="precision"):
        fit_policy(params, opt, X_hat, U_hat, K, key, dataclasses.replace(cfg, use_precision=True), prec[..., 0])
    with pytest.raises(ValueError, match="dx"):
        policy_apply(params, X_hat[0, 0, :-1])
    with pytest.raises(ValueError, match="scale"):
        draw_samples(key, X_hat, U_hat, K, 3, np.ones(2))
    with pytest.raises(ValueError, match="sample_dtype"):
        PolicyFitConfig(sample_dtype="bfloat16")
    with pytest.raises(ValueError, match="step_dtype"):
        PolicyFitConfig(step_dtype="float16")
    with pytest.raises(ValueError, match="std_floor"):
        init_policy(key, X_hat, U_hat, std_floor=0.0)
    with pytest.raises(ValueError, match="share"):
        init_policy(key, X_hat, U_hat[:1])


def test_fit_status_flags_nonfinite_data_and_results():
    """Issue 15: a NaN in the training set or in the warm start gives a status, as iLQG does."""
    from gpsjax.policy import fit as pf
    X_hat, U_hat, K, prec = _small_problem(9)
    params = init_jit(jax.random.key(9), X_hat, U_hat)
    opt = init_opt_state(params, SMALL)
    fit = lambda p, o, U: fit_jit(p, o, X_hat, U, K, jax.random.key(1), SMALL)[2]["status"]
    assert int(fit(params, opt, U_hat)) == pf.STATUS_OK
    U_bad = U_hat.copy()
    U_bad[0, 1, 0] = np.nan  # one NaN label
    assert int(fit(params, opt, U_bad)) == pf.STATUS_NONFINITE  # it spreads into the parameters
    nan_opt = jax.tree.map(lambda a: a * np.nan if jnp.issubdtype(a.dtype, jnp.floating) else a, opt)
    assert int(fit(params, nan_opt, U_hat)) == pf.STATUS_NONFINITE
    # data non-finite but the result finite (a zero-weight point): the data status
    x = np.ones((4, params.dx))
    u = np.zeros((4, params.du))
    W = np.ones((4, params.du, params.du))
    x[0, 0], W[0] = np.inf, 0.0
    m = regress_jit(params, opt, x, u, jax.random.key(0), SMALL, W)[2]
    assert int(m["status"]) in (pf.STATUS_NONFINITE_DATA, pf.STATUS_NONFINITE)
    # a caller's own finiteness flag (fit_policy's, from the arrays the set is drawn from)
    # stands for the pass over the points
    x[0, 0] = 1.0
    flag = lambda f: int(regress_jit(params, opt, x, u, jax.random.key(0), SMALL, W, data_finite=f)[2]["status"])
    assert flag(jnp.asarray(False)) == pf.STATUS_NONFINITE_DATA and flag(jnp.asarray(True)) == pf.STATUS_OK
    assert flag(None) == pf.STATUS_OK


@pytest.mark.parametrize("P,B", [(63000, 1024), (97, 10), (1, 1), (64, 64)])
def test_minibatch_walk_visits_every_point_once_per_pass(P, B):
    """minibatch_indices is a bijection of the P points per P consecutive rows (as one
    random permutation was), from any offset, and its stride is coprime with P."""
    from gpsjax.policy.fit import golden_stride, minibatch_indices

    a = golden_stride(P)
    assert math.gcd(a, P) == 1
    steps = -(-P // B)  # enough minibatches to cover P rows
    for offset in (0, P // 3):
        rows = np.concatenate([np.asarray(minibatch_indices(offset, i, B, P)) for i in range(steps)])[:P]
        assert sorted(rows.tolist()) == list(range(P))
    if P > 1000:  # a minibatch spreads over the points: every tenth of them is hit
        first = np.asarray(minibatch_indices(0, 0, B, P))
        assert np.all(np.bincount(first * 10 // P, minlength=10) > 0.8 * B / 10)


@pytest.mark.parametrize("P,B,weighted", [(97, 10, True), (50, 50, False), (300, 64, False)])
def test_minibatch_windows_are_the_walk_gathered_each_step(P, B, weighted):
    """regress_policy takes minibatch i as a window of the walk laid out once per fit; the
    reference gathers minibatch_indices(offset, i, B, P) every step, as the walk defines
    it, and normalizes them there (the fit normalizes its points once). Same rows in the same order: the fits agree to rounding (the two programs fuse
    apart; a row out of place moves them by far more)."""
    import optax

    from gpsjax.policy.fit import _loss, make_optimizer, minibatch_indices
    from gpsjax.policy.network import normalize

    rng = np.random.default_rng(P)
    x = jnp.asarray(rng.normal(size=(P, 3)))
    u = jnp.asarray(rng.normal(size=(P, 1)))
    W = jnp.asarray(rng.uniform(0.5, 2.0, size=(P, 1, 1))) if weighted else None
    params = init_policy(jax.random.key(1), x, u)
    config = PolicyFitConfig(num_steps=2 * P // B + 3, batch_size=B)  # over two passes and a bit
    key = jax.random.key(P + 1)
    opt_state = init_opt_state(params, config)

    @jax.jit
    def reference(net, state):
        offset, opt = jax.random.randint(key, (), 0, P), make_optimizer(config)

        def step(carry, i):
            net, state = carry
            idx = minibatch_indices(offset, i, B, P)
            z = normalize(params, x[idx])  # normalized each step, as the fit did before 2026-12-25
            loss, g = jax.value_and_grad(_loss)(net, params, z, u[idx], None if W is None else W[idx])
            updates, state = opt.update(g, state, net)
            return (optax.apply_updates(net, updates), state), loss

        return jax.lax.scan(step, (net, state), jnp.arange(config.num_steps))

    (net, _), losses = reference(params.net, opt_state)
    got, _, m = regress_jit(params, opt_state, x, u, key, config, W)
    np.testing.assert_allclose(np.asarray(m["loss"]), np.asarray(losses), rtol=1e-12, atol=0)
    for a, b in zip(jax.tree.leaves(got.net), jax.tree.leaves(net)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-15)
