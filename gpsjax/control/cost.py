r"""Costs: the policy-deviation term and the quadratic expansion of any per-step cost.

A cost is a per-timestep function ``l(x: [dx], u: [du], t) -> scalar``; ``t``
runs over 0..T-1 for the running steps and ``t == T`` is the terminal step,
where ``u`` is ignored. ``t`` may be a traced integer (the expansion vmaps over
it), so time enters through ``jnp.where``, never through Python branching. The
functions made here carry their horizon as an attribute ``l.T``. The pouring task's
cost is ``gpsjax.tasks.cost``.

The policy-deviation term
-------------------------
``l*(x, u, t) = l(x, u, t) + lam ||u - pi(x, t)||^2`` for t < T (the paper's
l*). By default ``pi`` is linearized at the expansion point inside the term
(Gauss-Newton): value and gradient are exact, but the Hessian drops
``pi``'s second derivatives, so the term's Hessian is ``2 lam [-J, I]^T [-J, I]``,
positive semidefinite whatever the network, and it cannot make ``Q_uu``
indefinite.
"""

from __future__ import annotations

from typing import Callable

from flax import struct
import jax
import jax.numpy as jnp
import numpy as np

Cost = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


def _check_horizon(T) -> int:
    if not isinstance(T, int) or isinstance(T, bool) or T < 1:
        raise ValueError(f"horizon T must be an int >= 1, got {T!r}")
    return T


def _is_concrete(v) -> bool:
    return not isinstance(v, jax.core.Tracer)


def policy_deviation_cost(l: Cost, pi, lam, T: int | None = None, *, gauss_newton: bool = True) -> Cost:
    """l*(x, u, t) = l(x, u, t) + lam ||u - pi(x, t)||^2 for t < T; l(x, u, T) at T.

    pi(x: [dx], t) -> [du], any differentiable function (the Flax policy, or a
    previous linear controller as a trust region, see controller_as_policy).
    lam: scalar >= 0 (may be traced). T defaults to l.T.
    gauss_newton: linearize pi at the expansion point (see module docstring).
    """
    if T is None:
        T = getattr(l, "T", None)
        if T is None:
            raise ValueError("policy_deviation_cost needs the horizon T: pass T= or a cost with attribute l.T")
    T = _check_horizon(T)
    if _is_concrete(lam):
        lam_v = np.asarray(lam)
        if lam_v.ndim != 0 or not np.isfinite(lam_v) or float(lam_v) < 0:
            raise ValueError(f"policy_deviation_cost: lam must be a finite scalar >= 0, got {lam!r}")

    def pi_gn(x, t):
        x0 = jax.lax.stop_gradient(x)
        y, dy = jax.jvp(lambda xx: pi(xx, t), (x0,), (x - x0,))
        return y + dy

    pol = pi_gn if gauss_newton else pi

    def l_star(x, u, t):
        dev = u - pol(x, t)
        if dev.shape != u.shape:
            raise ValueError(f"policy output shape {dev.shape} does not match u {u.shape}")
        return l(x, u, t) + jnp.where(jnp.asarray(t) < T, lam * jnp.sum(dev**2), 0.0)

    l_star.T = T
    return l_star


@struct.dataclass
class QuadraticCost:
    """Second-order Taylor expansion of l around (X, U).

    l(X_t + dx, U_t + du, t) ~ l + lx.dx + lu.du + 1/2 dx'lxx dx + du'lux dx + 1/2 du'luu du.
    X: [T+1, dx]; U: [T, du]; l: [T+1]; lx: [T+1, dx]; lxx: [T+1, dx, dx];
    lu: [T, du]; luu: [T, du, du]; lux: [T, du, dx]. Row T is the terminal step.
    """

    X: jax.Array
    U: jax.Array
    l: jax.Array
    lx: jax.Array
    lu: jax.Array
    lxx: jax.Array
    luu: jax.Array
    lux: jax.Array


def quadratize(l: Cost, X: jax.Array, U: jax.Array) -> QuadraticCost:
    """Expand l around the trajectory by autodiff, vmapped over t.

    X: [T+1, dx]; U: [T, du]. The terminal row is l(X_T, 0, T).
    """
    if X.ndim != 2 or U.ndim != 2 or X.shape[0] != U.shape[0] + 1:
        raise ValueError(f"quadratize wants X: [T+1, dx], U: [T, du]; got X {X.shape}, U {U.shape}")
    T, du = U.shape
    dx = X.shape[1]
    U_pad = jnp.concatenate([U, jnp.zeros((1, du), U.dtype)], axis=0)

    def one(x, u, t):
        f = lambda z: l(z[:dx], z[dx:], t)
        z = jnp.concatenate([x, u])
        val, g = jax.value_and_grad(f)(z)
        H = jax.hessian(f)(z)
        return val, g, 0.5 * (H + H.T)

    val, g, H = jax.vmap(one)(X, U_pad, jnp.arange(T + 1))
    return QuadraticCost(
        X=X,
        U=U,
        l=val,
        lx=g[:, :dx],
        lu=g[:T, dx:],
        lxx=H[:, :dx, :dx],
        luu=H[:T, dx:, dx:],
        lux=H[:T, dx:, :dx],
    )


def stage_costs(l: Cost, X: jax.Array, U: jax.Array) -> jax.Array:
    """[l(X_0, U_0, 0), ..., l(X_{T-1}, U_{T-1}, T-1), l(X_T, 0, T)]. X: [T+1, dx]; U: [T, du]
    -> [T+1]."""
    T, du = U.shape
    # one vmap over the T + 1 rows (as quadratize's), so l is traced once, not twice
    return jax.vmap(l)(X, jnp.concatenate([U, jnp.zeros((1, du), U.dtype)]), jnp.arange(T + 1))


def total_cost(l: Cost, X: jax.Array, U: jax.Array) -> jax.Array:
    """sum_{t<T} l(X_t, U_t, t) + l(X_T, 0, T). X: [T+1, dx]; U: [T, du] -> scalar."""
    return summed_stages(stage_costs(l, X, U))


def summed_stages(c: jax.Array) -> jax.Array:
    """A trajectory's total from its stage costs c: [T+1] (stage_costs', or quadratize's l): the
    running sum, then the terminal cost, as total_cost always summed (the same rounding)."""
    return jnp.sum(c[:-1]) + c[-1]
