"""iLQG against an independent NumPy Riccati solver, a pendulum swing-up against SciPy, and the numerics."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

from gpsjax.control import linalg
from gpsjax.control.controller import (
    Trajectory,
    controller_action,
    controller_as_policy,
    controller_from_precision,
    controller_from_trajectory,
    controller_mean,
)
from gpsjax.control.cost import quadratize, total_cost
from gpsjax.control.ilqg import (
    STATUS_FAILED,
    STATUS_OK,
    STATUS_REGULARIZED,
    ILQGConfig,
    backward_pass,
    forward_pass,
    ilqg_step,
)
from gpsjax.dynamics.linear_gaussian import LinearGaussianDynamics


# ---------------------------------------------------------------- LQ problems


def random_lq(seed, T=6, dx=3, du=2, uu_shift=0.0):
    """Random time-varying LQ problem with affine terms, and an inconsistent nominal.

    Cost l(x, u, t) = 1/2 z'C_t z + c_t'z with z = [x; u] (t < T); the x-block at T.
    """
    rng = np.random.default_rng(seed)
    n = dx + du
    F = np.concatenate(
        [np.eye(dx)[None] + 0.3 * rng.standard_normal((T, dx, dx)), 0.7 * rng.standard_normal((T, dx, du))], axis=2
    )
    f = 0.3 * rng.standard_normal((T, dx))
    A = rng.standard_normal((T + 1, n, n))
    C = np.einsum("tij,tkj->tik", A, A) / n + 0.2 * np.eye(n)
    C[:, dx:, dx:] += uu_shift * np.eye(du)
    c = rng.standard_normal((T + 1, n))
    x0 = rng.standard_normal(dx)
    X = rng.standard_normal((T + 1, dx))
    U = rng.standard_normal((T, du))
    dyn = LinearGaussianDynamics(
        F=jnp.asarray(F), f=jnp.asarray(f), Sigma=jnp.tile(0.01 * jnp.eye(dx), (T, 1, 1)),
        x0_mean=jnp.asarray(x0), x0_cov=0.01 * jnp.eye(dx),
    )
    return dict(F=F, f=f, C=C, c=c, x0=x0, X=X, U=U, dyn=dyn, traj=Trajectory(X=jnp.asarray(X), U=jnp.asarray(U)))


def lq_cost(C, c, dx):
    C, c = jnp.asarray(C), jnp.asarray(c)
    T = C.shape[0] - 1

    def l(x, u, t):
        z = jnp.concatenate([x, u])
        full = 0.5 * z @ C[t] @ z + c[t] @ z
        term = 0.5 * x @ C[t][:dx, :dx] @ x + c[t][:dx] @ x
        return jnp.where(t == T, term, full)

    l.T = T
    return l


def numpy_riccati(F, f, C, c, x0):
    """Absolute-form time-varying affine LQR: u_t = K_t x + k_t, V_t(x) = 1/2 x'P_t x + p_t'x + s_t."""
    T, dx, n = F.shape
    P, p, s = C[T][:dx, :dx].copy(), c[T][:dx].copy(), 0.0
    Ks, ks, Ps, ps, ss = [None] * T, [None] * T, [None] * (T + 1), [None] * (T + 1), [None] * (T + 1)
    Ps[T], ps[T], ss[T] = P, p, s
    for t in reversed(range(T)):
        H = C[t] + F[t].T @ P @ F[t]
        h = c[t] + F[t].T @ (P @ f[t] + p)
        s_t = s + 0.5 * f[t] @ P @ f[t] + p @ f[t]
        Hxx, Hxu, Huu = H[:dx, :dx], H[:dx, dx:], H[dx:, dx:]
        hx, hu = h[:dx], h[dx:]
        K = -np.linalg.solve(Huu, Hxu.T)
        k = -np.linalg.solve(Huu, hu)
        P = Hxx + Hxu @ K
        P = 0.5 * (P + P.T)
        p = hx + Hxu @ k
        s = s_t + 0.5 * hu @ k
        Ks[t], ks[t], Ps[t], ps[t], ss[t] = K, k, P, p, s
    X = [x0]
    U = []
    for t in range(T):
        U.append(Ks[t] @ X[-1] + ks[t])
        X.append(F[t] @ np.concatenate([X[-1], U[-1]]) + f[t])
    X, U = np.array(X), np.array(U)
    J = 0.5 * x0 @ Ps[0] @ x0 + ps[0] @ x0 + ss[0]
    return dict(K=np.array(Ks), k=np.array(ks), P=np.array(Ps), p=np.array(ps), X=X, U=U, J=J)


def numpy_total_cost(C, c, X, U):
    T, dx = U.shape[0], X.shape[1]
    J = 0.0
    for t in range(T):
        z = np.concatenate([X[t], U[t]])
        J += 0.5 * z @ C[t] @ z + c[t] @ z
    return J + 0.5 * X[T] @ C[T][:dx, :dx] @ X[T] + c[T][:dx] @ X[T]


def close(a, b, tol=1e-8):
    a, b = np.asarray(a), np.asarray(b)
    np.testing.assert_allclose(a, b, rtol=tol, atol=tol * max(1.0, np.max(np.abs(b))))


@pytest.mark.parametrize("seed, du", [(0, 2), (1, 2), (6, 1)])  # du = 1: the closed-form factor
def test_backward_pass_equals_numpy_riccati(seed, du):
    P = random_lq(seed, du=du)
    dx = P["X"].shape[1]
    l = lq_cost(P["C"], P["c"], dx)
    ref = numpy_riccati(P["F"], P["f"], P["C"], P["c"], P["x0"])
    assert np.isclose(numpy_total_cost(P["C"], P["c"], ref["X"], ref["U"]), ref["J"], rtol=1e-10)

    qc = quadratize(l, P["traj"].X, P["traj"].U)
    bp = jax.jit(backward_pass)(P["dyn"], qc, 0.0)
    assert bool(bp.ok) and int(bp.status) == STATUS_OK and int(bp.tries) == 1
    X, U = P["X"], P["U"]
    close(bp.K, ref["K"])
    # deviation feedforward -> absolute: u = U_t + k_t + K_t (x - X_t)
    close(U + np.asarray(bp.k) - np.einsum("tux,tx->tu", ref["K"], X[:-1]), ref["k"])
    close(bp.Vxx, ref["P"])
    close(bp.Vx, ref["p"] + np.einsum("tij,tj->ti", ref["P"], X))
    nominal = numpy_total_cost(P["C"], P["c"], X, U)
    close(bp.expected_improvement, nominal - ref["J"])


@pytest.mark.parametrize("seed", [2, 3])
def test_one_step_reaches_lq_optimum(seed):
    P = random_lq(seed)
    dx = P["X"].shape[1]
    l = lq_cost(P["C"], P["c"], dx)
    ref = numpy_riccati(P["F"], P["f"], P["C"], P["c"], P["x0"])
    step = jax.jit(lambda d, tr: ilqg_step(d, l, tr))
    new, ctrl, info = step(P["dyn"], P["traj"])
    assert float(info["alpha"]) == 1.0 and bool(info["ok"])
    close(new.X, ref["X"])
    close(new.U, ref["U"])
    close(info["cost_after"], ref["J"])
    close(info["cost_before"], numpy_total_cost(P["C"], P["c"], P["X"], P["U"]))
    close(info["expected_improvement"], info["cost_before"] - info["cost_after"])
    close(ctrl.K, ref["K"])
    close(ctrl.k, ref["k"])

    new2, ctrl2, info2 = step(P["dyn"], new)
    close(new2.X, new.X)
    close(new2.U, new.U)
    close(ctrl2.K, ctrl.K)
    close(ctrl2.k, ctrl.k)
    assert abs(float(info2["expected_improvement"])) < 1e-8 * max(1.0, abs(ref["J"]))
    assert abs(float(info2["cost_before"] - info2["cost_after"])) < 1e-8 * max(1.0, abs(ref["J"]))


def test_forward_pass_matches_numpy():
    P = random_lq(4)
    rng = np.random.default_rng(40)
    T, du = P["U"].shape
    dx = P["X"].shape[1]
    K = rng.standard_normal((T, du, dx))
    k = rng.standard_normal((T, du))
    alpha = 0.37
    out = jax.jit(forward_pass)(P["dyn"], P["traj"], jnp.asarray(K), jnp.asarray(k), alpha)
    x = P["x0"]
    Xr, Ur = [x], []
    for t in range(T):
        u = P["U"][t] + alpha * k[t] + K[t] @ (x - P["X"][t])
        x = P["F"][t] @ np.concatenate([x, u]) + P["f"][t]
        Xr.append(x)
        Ur.append(u)
    close(out.X, np.array(Xr), 1e-12)
    close(out.U, np.array(Ur), 1e-12)


# ---------------------------------------------------------------- regularization


@pytest.mark.parametrize("du", [2, 1])
def test_indefinite_quu_is_regularized_without_nan(du):
    P = random_lq(5, du=du, uu_shift=-6.0)
    dx = P["X"].shape[1]
    l = lq_cost(P["C"], P["c"], dx)
    qc = quadratize(l, P["traj"].X, P["traj"].U)
    # the plain pass does hit a non-PD Quu (measured, not assumed)
    Fu = P["F"][-1][:, dx:]
    Quu_last = P["C"][-2][dx:, dx:] + Fu.T @ P["C"][-1][:dx, :dx] @ Fu
    assert np.min(np.linalg.eigvalsh(Quu_last)) < 0

    bp = jax.jit(backward_pass)(P["dyn"], qc, 0.0)
    assert bool(bp.ok) and int(bp.status) == STATUS_REGULARIZED
    assert float(bp.reg) > 0 and int(bp.tries) > 1
    for leaf in jax.tree.leaves(bp):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.all(np.linalg.eigvalsh(np.asarray(bp.Q_uu)) > 0)
    # the reg found is the first on the ladder that works: one rung lower fails
    cfg = ILQGConfig()
    lower = float(bp.reg) / cfg.reg_factor
    if lower >= cfg.reg_min:
        bad = backward_pass(P["dyn"], qc, lower, dataclasses.replace(cfg, max_tries=1))
        assert not bool(bad.ok)

    new, ctrl, info = jax.jit(lambda d, tr: ilqg_step(d, l, tr))(P["dyn"], P["traj"])
    assert bool(info["ok"]) and int(info["status"]) == STATUS_REGULARIZED
    for leaf in jax.tree.leaves((new, ctrl, info)):
        assert np.all(np.isfinite(np.asarray(leaf)))


@pytest.mark.parametrize("n", [1, 3])
def test_small_spd_linalg_equals_numpy(n):
    """gpsjax.control.linalg (closed form at n = 1) against NumPy on fresh SPD matrices, and
    LAPACK's failure kept: a matrix that is not positive definite gets a NaN factor."""
    rng = np.random.default_rng(40 + n)
    G = rng.standard_normal((7, n, n))
    A = G @ np.swapaxes(G, -1, -2) + 0.1 * np.eye(n)
    B = rng.standard_normal((n, 4))
    L = np.asarray(jax.jit(linalg.cholesky)(jnp.asarray(A)))
    np.testing.assert_allclose(L, np.linalg.cholesky(A), rtol=1e-13, atol=1e-13)
    X = np.asarray(jax.jit(linalg.cho_solve)(jnp.asarray(L[0]), jnp.asarray(B)))
    np.testing.assert_allclose(X, np.linalg.solve(A[0], B), rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(np.asarray(linalg.inverse_spd(jnp.asarray(L))), np.linalg.inv(A),
                               rtol=1e-11, atol=1e-12)
    for bad in (-A[0], 0.0 * A[0], np.full((n, n), np.nan)):
        got = np.asarray(linalg.cholesky(jnp.asarray(bad)))
        assert np.all(np.isnan(got)) == np.all(np.isnan(np.asarray(jnp.linalg.cholesky(jnp.asarray(bad)))))
        assert np.any(np.isnan(got))


def test_failed_regularization_returns_zero_gains_and_flag():
    P = random_lq(5, uu_shift=-6.0)
    dx = P["X"].shape[1]
    l = lq_cost(P["C"], P["c"], dx)
    cfg = ILQGConfig(max_tries=3)  # reg 0, 1e-6, 1e-5: never enough
    qc = quadratize(l, P["traj"].X, P["traj"].U)
    bp = jax.jit(lambda d, q: backward_pass(d, q, config=cfg))(P["dyn"], qc)
    assert not bool(bp.ok) and int(bp.status) == STATUS_FAILED and int(bp.tries) == 3
    assert np.isclose(float(bp.reg), 1e-5)
    assert np.all(np.asarray(bp.K) == 0) and np.all(np.asarray(bp.k) == 0)
    new, ctrl, info = jax.jit(lambda d, tr: ilqg_step(d, l, tr, config=cfg))(P["dyn"], P["traj"])
    assert not bool(info["ok"]) and int(info["status"]) == STATUS_FAILED
    for leaf in jax.tree.leaves((new, ctrl, info)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    close(new.X, P["X"], 0)
    assert np.all(np.asarray(ctrl.K) == 0)
    close(ctrl.k, P["U"], 0)
    # NaN in the cost expansion: every try fails, still no NaN out
    qc_nan = qc.replace(luu=qc.luu.at[2].set(jnp.nan))
    bp = backward_pass(P["dyn"], qc_nan)
    assert not bool(bp.ok)
    for leaf in jax.tree.leaves(bp):
        assert np.all(np.isfinite(np.asarray(leaf)))


def test_config_validation():
    for kw in [
        dict(reg_init=-1.0), dict(reg_min=0.0), dict(reg_factor=1.0), dict(reg_max=1e-9),
        dict(max_tries=0), dict(alphas=()), dict(alphas=(1.0, -0.5)), dict(alphas=[1.0]),
        dict(reg_init=float("nan")),
    ]:
        name = next(iter(kw))
        with pytest.raises(ValueError, match=name):
            ILQGConfig(**kw)
    P = random_lq(0)
    l = lq_cost(P["C"], P["c"], 3)
    bad = Trajectory(X=P["traj"].X[:-1], U=P["traj"].U)
    with pytest.raises(ValueError, match="X"):
        ilqg_step(P["dyn"], l, bad)
    bad = Trajectory(X=P["traj"].X, U=jnp.zeros((P["U"].shape[0], 3)))
    with pytest.raises(ValueError, match="F"):
        ilqg_step(P["dyn"], l, bad)


# ---------------------------------------------------------------- policy term


def mlp_policy(seed, dx, du):
    rng = np.random.default_rng(seed)
    W1 = jnp.asarray(rng.standard_normal((8, dx)))
    b1 = jnp.asarray(rng.standard_normal(8))
    W2 = jnp.asarray(0.5 * rng.standard_normal((du, 8)))
    return lambda x, t: W2 @ jnp.tanh(W1 @ x + b1) + 0.1 * t


def test_larger_lambda_moves_controller_toward_policy_linearization():
    P = random_lq(6)
    T, du = P["U"].shape
    dx = P["X"].shape[1]
    l = lq_cost(P["C"], P["c"], dx)
    pi = mlp_policy(60, dx, du)
    X = P["traj"].X[:-1]
    J = jax.vmap(lambda x, t: jax.jacfwd(pi)(x, t))(X, jnp.arange(T))
    c = jax.vmap(pi)(X, jnp.arange(T)) - jnp.einsum("tux,tx->tu", J, X)
    # the backward pass's full step: a line search would mix in alpha < 1 of the feedforward
    cfg = ILQGConfig(alphas=(1.0,))
    step = jax.jit(lambda lam: ilqg_step(P["dyn"], l, P["traj"], policy=pi, lam=lam, config=cfg))
    dK, dk = [], []
    for lam in [0.0, 0.1, 1.0, 10.0, 100.0, 1e3, 1e4, 1e5]:
        _, ctrl, info = step(lam)
        assert bool(info["ok"])
        dK.append(float(jnp.linalg.norm(ctrl.K - J)))
        dk.append(float(jnp.linalg.norm(ctrl.k - c)))
    assert np.all(np.diff(dK) < 0), dK
    assert np.all(np.diff(dk) < 0), dk
    assert dK[-1] < 2e-3 * dK[0] and dk[-1] < 2e-3 * dk[0]  # ~ 1/lam


def test_previous_controller_as_trust_region():
    P = random_lq(7)
    T, du = P["U"].shape
    dx = P["X"].shape[1]
    l = lq_cost(P["C"], P["c"], dx)
    rng = np.random.default_rng(70)
    prev = controller_from_trajectory(P["traj"], jnp.asarray(0.3 * rng.standard_normal((T, du, dx))))
    step = jax.jit(lambda lam: ilqg_step(P["dyn"], l, P["traj"], policy=controller_as_policy(prev), lam=lam))
    _, ctrl, _ = step(1e6)
    close(ctrl.K, prev.K, 1e-4)
    close(ctrl.k, prev.k, 1e-4)


# ---------------------------------------------------------------- controller


def test_controller_pytree():
    rng = np.random.default_rng(8)
    T, dx, du = 5, 4, 2
    traj = Trajectory(X=jnp.asarray(rng.standard_normal((T + 1, dx))), U=jnp.asarray(rng.standard_normal((T, du))))
    K = jnp.asarray(rng.standard_normal((T, du, dx)))
    A = rng.standard_normal((T, du, du))
    Q = np.einsum("tij,tkj->tik", A, A) + 0.5 * np.eye(du)
    ctrl = controller_from_precision(traj, K, jnp.asarray(Q))
    close(ctrl.cov, np.linalg.inv(Q), 1e-10)
    close(np.einsum("tij,tkj->tik", ctrl.chol_cov, ctrl.chol_cov), np.linalg.inv(Q), 1e-10)
    assert np.allclose(np.triu(np.asarray(ctrl.chol_cov), 1), 0)
    close(ctrl.inv_cov, Q, 1e-12)
    x = rng.standard_normal(dx)
    noise = rng.standard_normal(du)
    for t in range(T):
        mean = np.asarray(traj.U[t]) + np.asarray(K[t]) @ (x - np.asarray(traj.X[t]))
        close(controller_mean(ctrl, jnp.asarray(x), t), mean, 1e-12)
        L = np.linalg.cholesky(np.linalg.inv(Q[t]))
        close(controller_action(ctrl, jnp.asarray(x), t, jnp.asarray(noise)), mean + L @ noise, 1e-10)
    ctrl2 = controller_from_trajectory(traj, K, 0.25)
    close(ctrl2.cov, np.tile(0.25 * np.eye(du), (T, 1, 1)), 1e-14)
    close(ctrl2.k, ctrl.k, 1e-14)
    with pytest.raises(ValueError, match="K"):
        controller_from_trajectory(traj, K[:, :, :-1])


# ---------------------------------------------------------------- pendulum swing-up

DT, T_PEND = 0.1, 30


def pend_step(x, u, t):
    omega = x[1] + DT * (-9.81 * jnp.sin(x[0]) - 0.2 * x[1] + u[0])
    return jnp.stack([x[0] + DT * omega, omega])


def pend_cost(x, u, t):
    running = 0.01 * jnp.sum(u**2) + 0.05 * (x[0] - jnp.pi) ** 2
    terminal = 10.0 * ((x[0] - jnp.pi) ** 2 + 0.1 * x[1] ** 2)
    return jnp.where(t == T_PEND, terminal, running)


pend_cost.T = T_PEND


def linearize(X, U):
    """Glue: the known pendulum linearized around (X, U) into LinearGaussianDynamics."""
    T = U.shape[0]
    dx = X.shape[1]

    def one(x, u, t):
        z = jnp.concatenate([x, u])
        F = jax.jacfwd(lambda zz: pend_step(zz[:dx], zz[dx:], t))(z)
        return F, pend_step(x, u, t) - F @ z

    F, f = jax.vmap(one)(X[:-1], U, jnp.arange(T))
    return LinearGaussianDynamics(
        F=F, f=f, Sigma=jnp.tile(1e-6 * jnp.eye(dx), (T, 1, 1)), x0_mean=X[0], x0_cov=1e-6 * jnp.eye(dx)
    )


def test_pendulum_swing_up_matches_scipy():
    x0 = jnp.zeros(2)
    cfg = ILQGConfig(alphas=(1.0, 0.5, 0.25, 0.1, 0.03, 0.01, 0.003, 0.001))  # no alpha = 0 safety net

    def true_rollout(U):
        def body(x, inp):
            t, u = inp
            return pend_step(x, u, t), x
        xT, Xs = jax.lax.scan(body, x0, (jnp.arange(T_PEND), U))
        return jnp.concatenate([Xs, xT[None]])

    @jax.jit
    def it(traj):
        new, ctrl, info = ilqg_step(linearize(traj.X, traj.U), pend_cost, traj, config=cfg, step_fn=pend_step)
        return new, info

    U = jnp.zeros((T_PEND, 1))
    traj = Trajectory(X=true_rollout(U), U=U)
    costs = [float(total_cost(pend_cost, traj.X, traj.U))]
    for _ in range(40):
        traj, info = it(traj)
        assert bool(info["ok"])
        costs.append(float(info["cost_after"]))
    costs = np.array(costs)
    # the returned trajectory is a true rollout and its cost is the reported one
    close(traj.X, true_rollout(traj.U), 1e-10)
    close(total_cost(pend_cost, traj.X, traj.U), costs[-1], 1e-12)
    assert np.all(np.diff(costs) <= 1e-12 * costs[:-1]), costs
    assert costs[-1] < 0.2 * costs[0]

    def J(Uf):
        U = jnp.reshape(Uf, (T_PEND, 1))
        return total_cost(pend_cost, true_rollout(U), U)

    vg = jax.jit(jax.value_and_grad(J))
    res = scipy.optimize.minimize(
        lambda u: tuple(np.asarray(a) for a in vg(jnp.asarray(u))), np.zeros(T_PEND), jac=True,
        method="L-BFGS-B", options=dict(maxiter=20000, maxfun=40000, ftol=1e-15, gtol=1e-10),
    )
    assert abs(costs[-1] - res.fun) <= 0.01 * res.fun, (costs[-1], res.fun)


# ---------------------------------------------------------------- jit, vmap


def test_jit_equals_eager():
    # backward + forward pass with scan and while_loop run as Python loops (the retries too)
    P = random_lq(10, T=3, uu_shift=-6.0)
    qc = quadratize(lq_cost(P["C"], P["c"], P["X"].shape[1]), P["traj"].X, P["traj"].U)

    def fn(d, q, tr):
        bp = backward_pass(d, q)
        return bp, forward_pass(d, tr, bp.K, bp.k, 0.7)

    jitted = jax.jit(fn)(P["dyn"], qc, P["traj"])
    with jax.disable_jit():
        eager = fn(P["dyn"], qc, P["traj"])
    assert int(eager[0].tries) == int(jitted[0].tries) > 1
    for a, b in zip(jax.tree.leaves(jitted), jax.tree.leaves(eager)):
        close(a, b, 1e-10)


def test_vmap_over_conditions_equals_loop():
    Ps = [random_lq(100 + i, T=5) for i in range(10)]
    dx = Ps[0]["X"].shape[1]
    l = lq_cost(Ps[0]["C"], Ps[0]["c"], dx)
    pi = mlp_policy(11, dx, Ps[0]["U"].shape[1])
    fn = lambda d, tr: ilqg_step(d, l, tr, policy=pi, lam=0.3)
    stack = lambda *xs: jnp.stack(xs)
    dyn = jax.tree.map(stack, *[P["dyn"] for P in Ps])
    traj = jax.tree.map(stack, *[P["traj"] for P in Ps])
    batched = jax.jit(jax.vmap(fn))(dyn, traj)
    single = jax.jit(fn)
    for i, P in enumerate(Ps):
        one = single(P["dyn"], P["traj"])
        for a, b in zip(jax.tree.leaves(batched), jax.tree.leaves(one)):
            close(np.asarray(a)[i], b, 1e-10)
