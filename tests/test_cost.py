"""The pouring cost against a NumPy transcription of its formula, and its expansion against finite differences."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gpsjax.config import PouringCost
from gpsjax.tasks.cost import make_pouring_cost
from gpsjax.control.cost import (
    policy_deviation_cost,
    quadratize,
    total_cost,
)

T = 8


def np_pouring_cost(p: PouringCost, T, x, u, t):
    """The module docstring's formula, in NumPy."""
    theta, r, dr = x[0], x[1], x[2]
    limit = p.angle_limit * (max(-theta, 0.0) ** 2 + max(theta - p.angle_max, 0.0) ** 2)
    if p.end_steps > 0:
        w = min(max((t - (T - p.end_steps)) / p.end_steps, 0.0), 1.0)
    else:
        w = 1.0 if t == T else 0.0
    end = w * (p.upright * theta**2 + p.settle * dr**2)
    if t == T:
        a = p.final_l1_alpha
        return limit + end + p.final_l2 * r**2 + p.final_l1 * (math.sqrt(r**2 + a**2) - a)
    return limit + end + p.running_l2 * r**2 + p.flow * dr**2 + p.action * float(np.sum(u**2))


def random_state(rng, n):
    """An augmented pouring state, newest first: [theta, grams remaining, change, grams in cup] * n."""
    s = np.stack(
        [rng.uniform(-0.5, 3.6, n), rng.uniform(-20, 100, n), rng.uniform(-15, 0, n), rng.uniform(100, 400, n)], axis=1
    )
    return s.reshape(-1)


def random_params(rng):
    return PouringCost(
        final_l2=float(rng.uniform(0.5, 2)), final_l1=float(rng.uniform(1, 20)), final_l1_alpha=float(rng.uniform(1, 3)),
        running_l2=float(rng.uniform(1e-5, 1e-3)), upright=float(rng.uniform(0.5, 2)), settle=float(rng.uniform(0.05, 1)),
        flow=float(rng.uniform(0.01, 0.5)), end_steps=3, action=float(rng.uniform(0.01, 1)), angle_limit=float(rng.uniform(1, 20)),
        angle_max=float(rng.uniform(2.5, 3.2)),
    )


@pytest.mark.parametrize("n", [1, 2, 4])
def test_pouring_cost_matches_numpy_formula(n):
    rng = np.random.default_rng(n)
    for params in [PouringCost(), random_params(rng), dataclasses.replace(random_params(rng), end_steps=0)]:
        l = make_pouring_cost(params, T)
        lj = jax.jit(l)
        for t in range(T + 1):
            x = random_state(rng, n)
            u = rng.uniform(-1, 1, 1)
            ref = np_pouring_cost(params, T, x, u, t)
            np.testing.assert_allclose(float(lj(jnp.asarray(x), jnp.asarray(u), t)), ref, rtol=1e-12)
            np.testing.assert_allclose(float(l(jnp.asarray(x), jnp.asarray(u), t)), ref, rtol=1e-12)
            # only the current rig state counts; u is ignored at T
            x2 = x.copy()
            x2[4:] = random_state(rng, n)[4:]
            u2 = u + 1.0
            v2 = float(lj(jnp.asarray(x2), jnp.asarray(u2), t))
            if t == T:
                np.testing.assert_allclose(v2, ref, rtol=1e-12)
            else:
                assert v2 != pytest.approx(ref, rel=1e-6)
                np.testing.assert_allclose(float(lj(jnp.asarray(x2), jnp.asarray(u), t)), ref, rtol=1e-12)


def test_final_error_dominates_running_terms():
    """Pouring 10 g too little or too much costs nearly all of a 10 g final error, however the
    grams are poured: what the running terms (the flow price among them) save or add on the
    extra grams is small beside it, so no plan trades the final precision for them."""
    TT = 50
    p = PouringCost()
    l = make_pouring_cost(p, TT)

    def pour(steps, grams, cost=l):
        """The total cost of: tip to 1 rad in 4 steps, pour `grams` evenly over `steps` steps,
        back upright in 4."""
        theta = np.concatenate([np.linspace(0, 1.0, 5), np.full(steps, 1.0), np.linspace(1.0, 0, 5)[1:],
                                np.zeros(TT + 1 - 9 - steps)])
        poured = np.clip((np.arange(TT + 1) - 5) / steps, 0, 1) * grams
        r = 100 - poured
        X = np.stack([theta, r, np.concatenate([[0.0], np.diff(r)]), 300 - poured], axis=1)
        U = (np.diff(theta) / 0.5)[:, None]
        return float(total_cost(cost, jnp.asarray(X), jnp.asarray(U)))

    x_err = np.array([0.0, -10.0, 0.0, 190.0])
    final_10g = float(l(jnp.asarray(x_err), jnp.zeros(1), TT)) - float(l(jnp.asarray(0 * x_err), jnp.zeros(1), TT))
    assert final_10g > 150
    for steps in (12, 36):  # 17 g/s and 5.6 g/s
        exact = pour(steps, 100.0)
        for grams in (90.0, 110.0):
            assert pour(steps, grams) - exact > 0.8 * final_10g, (steps, grams, pour(steps, grams) - exact, final_10g)
    # without the flow price (the paper's cost) a 10 g final error costs more than 5 times the
    # running terms of the whole 12-step pour; the price makes a fast pour's running terms
    # about half of it, which is its purpose
    paper = make_pouring_cost(dataclasses.replace(p, flow=0.0), TT)
    running = pour(12, 100.0, paper) - float(paper(jnp.asarray([0.0, 0.0, 0.0, 200.0]), jnp.zeros(1), TT))
    assert final_10g > 5 * running, (final_10g, running)
    # and the final term is symmetric, increasing in |error|
    vals = [float(l(jnp.asarray(np.r_[0.0, e, 0.0, 200.0]), jnp.zeros(1), TT)) for e in [0, 1, 5, 10, -10, -5, -1]]
    assert vals[0] < vals[1] < vals[2] < vals[3]
    np.testing.assert_allclose(vals[1:4], vals[4:][::-1], rtol=1e-12)


def fd_derivatives(f, z):
    """Central differences of f: [n] -> scalar, all points in one vmapped call: (grad [n], hess [n, n])."""
    n = z.shape[0]
    h = 1e-4 * np.maximum(1.0, np.abs(z))
    E = np.eye(n) * h
    pts = [z + E[i] for i in range(n)] + [z - E[i] for i in range(n)]
    for i in range(n):
        for j in range(n):
            for si, sj in [(1, 1), (1, -1), (-1, 1), (-1, -1)]:
                pts.append(z + si * E[i] + sj * E[j])
    vals = np.asarray(jax.jit(jax.vmap(f))(jnp.asarray(np.array(pts))))
    g = (vals[:n] - vals[n : 2 * n]) / (2 * h)
    q = vals[2 * n :].reshape(n, n, 4)
    H = (q[..., 0] - q[..., 1] - q[..., 2] + q[..., 3]) / (4 * h[:, None] * h[None, :])
    return g, H


def check_against_fd(l, X, U):
    qc = quadratize(l, jnp.asarray(X), jnp.asarray(U))
    qc_jit = jax.jit(quadratize, static_argnums=0)(l, jnp.asarray(X), jnp.asarray(U))
    for a, b in zip(jax.tree.leaves(qc), jax.tree.leaves(qc_jit)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)
    TT, du = U.shape
    dx = X.shape[1]
    for t in range(TT + 1):
        u = U[t] if t < TT else np.zeros(du)
        z = np.concatenate([X[t], u])
        g, H = fd_derivatives(lambda zz: l(zz[:dx], zz[dx:], t), z)
        np.testing.assert_allclose(float(qc.l[t]), float(l(jnp.asarray(X[t]), jnp.asarray(u), t)), rtol=1e-13)
        gs = max(1.0, np.max(np.abs(g)))
        Hs = max(1.0, np.max(np.abs(H)))
        np.testing.assert_allclose(qc.lx[t], g[:dx], rtol=1e-6, atol=1e-7 * gs)
        np.testing.assert_allclose(qc.lxx[t], H[:dx, :dx], rtol=1e-6, atol=1e-6 * Hs)
        if t < TT:
            np.testing.assert_allclose(qc.lu[t], g[dx:], rtol=1e-6, atol=1e-7 * gs)
            np.testing.assert_allclose(qc.luu[t], H[dx:, dx:], rtol=1e-6, atol=1e-6 * Hs)
            np.testing.assert_allclose(qc.lux[t], H[dx:, :dx], rtol=1e-6, atol=1e-6 * Hs)
        else:
            np.testing.assert_allclose(g[dx:], 0.0, atol=1e-9)  # u ignored at T
    return qc


def random_trajectory(rng, n, TT=T):
    X = np.stack([random_state(rng, n) for _ in range(TT + 1)])
    # keep angles away from the joint-limit kinks, where the cost is only C1
    X[:, 0::4] = np.where(np.abs(X[:, 0::4]) < 0.05, 0.3, X[:, 0::4])
    X[:, 0::4] = np.where(np.abs(X[:, 0::4] - np.pi) < 0.05, 2.5, X[:, 0::4])
    return X, rng.uniform(-1, 1, (TT, 1))


def test_pouring_cost_derivatives_match_finite_differences():
    rng = np.random.default_rng(10)
    X, U = random_trajectory(rng, 2)
    X[0, 0], X[1, 0], X[2, 0] = -0.3, 3.5, 1.0  # both joint-limit penalties active somewhere
    qc = check_against_fd(make_pouring_cost(PouringCost(), T), X, U)
    assert qc.lx.shape == (T + 1, 8) and qc.lxx.shape == (T + 1, 8, 8)
    assert qc.lu.shape == (T, 1) and qc.luu.shape == (T, 1, 1) and qc.lux.shape == (T, 1, 8)


def mlp(seed, dx, du):
    rng = np.random.default_rng(seed)
    W1 = jnp.asarray(rng.standard_normal((6, dx)) / np.sqrt(dx))
    b1 = jnp.asarray(rng.standard_normal(6))
    W2 = jnp.asarray(rng.standard_normal((du, 6)))
    scale = jnp.asarray(np.tile([1.0, 0.01, 0.1, 0.005], dx // 4))  # radians vs grams
    return lambda x, t: W2 @ jnp.tanh(W1 @ (scale * x) + b1) + 0.05 * t


def test_policy_deviation_cost_exact_hessian_matches_finite_differences():
    rng = np.random.default_rng(11)
    X, U = random_trajectory(rng, 2)
    l = make_pouring_cost(PouringCost(), T)
    pi = mlp(12, 8, 1)
    check_against_fd(policy_deviation_cost(l, pi, 3.0, gauss_newton=False), X, U)


def test_policy_deviation_cost_gauss_newton():
    rng = np.random.default_rng(13)
    X, U = random_trajectory(rng, 2)
    l = make_pouring_cost(PouringCost(), T)
    pi = mlp(14, 8, 1)
    lam = 2.5
    exact = quadratize(policy_deviation_cost(l, pi, lam, gauss_newton=False), jnp.asarray(X), jnp.asarray(U))
    gn = quadratize(policy_deviation_cost(l, pi, lam), jnp.asarray(X), jnp.asarray(U))
    base = quadratize(l, jnp.asarray(X), jnp.asarray(U))
    for name in ["l", "lx", "lu"]:
        np.testing.assert_allclose(getattr(gn, name), getattr(exact, name), rtol=1e-12, atol=1e-12)
    dx = X.shape[1]
    for t in range(T + 1):
        u = U[t] if t < T else np.zeros(1)
        val = float(l(jnp.asarray(X[t]), jnp.asarray(u), t))
        if t == T:  # no policy term at the terminal step
            np.testing.assert_allclose(gn.l[t], val, rtol=1e-13)
            np.testing.assert_allclose(gn.lxx[t], base.lxx[t], rtol=1e-13, atol=1e-13)
            continue
        p = np.asarray(pi(jnp.asarray(X[t]), t))
        np.testing.assert_allclose(gn.l[t], val + lam * np.sum((u - p) ** 2), rtol=1e-12)
        # J by central differences of pi; Hessian of the term = 2 lam [-J, I]' [-J, I]
        h = 1e-6 * np.maximum(1.0, np.abs(X[t]))
        J = np.stack(
            [(np.asarray(pi(jnp.asarray(X[t] + h[i] * np.eye(dx)[i]), t)) - np.asarray(pi(jnp.asarray(X[t] - h[i] * np.eye(dx)[i]), t))) / (2 * h[i]) for i in range(dx)],
            axis=1,
        )
        A = np.concatenate([-J, np.eye(1)], axis=1)
        Hterm = 2 * lam * A.T @ A
        np.testing.assert_allclose(gn.lxx[t] - base.lxx[t], Hterm[:dx, :dx], rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(gn.luu[t] - base.luu[t], Hterm[dx:, dx:], rtol=1e-9)
        np.testing.assert_allclose(gn.lux[t] - base.lux[t], Hterm[dx:, :dx], rtol=1e-6, atol=1e-9)
        # and it differs from the exact Hessian (pi is curved), so the test can tell them apart
        assert np.max(np.abs(np.asarray(exact.lxx[t] - gn.lxx[t]))) > 1e-6


def test_total_cost_matches_sum():
    rng = np.random.default_rng(15)
    X, U = random_trajectory(rng, 1)
    p = PouringCost()
    ref = sum(np_pouring_cost(p, T, X[t], U[t], t) for t in range(T)) + np_pouring_cost(p, T, X[T], np.zeros(1), T)
    got = jax.jit(total_cost, static_argnums=0)(make_pouring_cost(p, T), jnp.asarray(X), jnp.asarray(U))
    np.testing.assert_allclose(float(got), ref, rtol=1e-12)


def test_validation():
    for field, bad in [
        ("final_l2", -1.0), ("final_l1", float("nan")), ("running_l2", float("inf")), ("upright", -0.1),
        ("settle", "1"), ("flow", -0.5), ("action", -1), ("angle_limit", None), ("final_l1_alpha", 0.0), ("angle_max", -1.0),
        ("end_steps", -1), ("end_steps", 2.5), ("final_l2", True),
    ]:
        with pytest.raises(ValueError, match=field):
            PouringCost(**{field: bad})
    with pytest.raises(ValueError, match="T"):
        make_pouring_cost(PouringCost(), 0)
    with pytest.raises(ValueError, match="end_steps"):
        make_pouring_cost(PouringCost(end_steps=6), 5)
    l = make_pouring_cost(PouringCost(), T)
    with pytest.raises(ValueError, match="x"):
        l(jnp.zeros(6), jnp.zeros(1), 0)
    with pytest.raises(ValueError, match="lam"):
        policy_deviation_cost(l, lambda x, t: x[:1], -1.0)
    with pytest.raises(ValueError, match="horizon"):
        policy_deviation_cost(lambda x, u, t: jnp.sum(x), lambda x, t: x[:1], 1.0)
    with pytest.raises(ValueError, match="X"):
        quadratize(l, jnp.zeros((T, 4)), jnp.zeros((T, 1)))
