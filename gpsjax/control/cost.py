r"""The pouring cost, the policy-deviation term, and their quadratic expansion.

A cost is a per-timestep function ``l(x: [dx], u: [du], t) -> scalar``; ``t``
runs over 0..T-1 for the running steps and ``t == T`` is the terminal step,
where ``u`` is ignored. ``t`` may be a traced integer (the expansion vmaps over
it), so time enters through ``jnp.where``, never through Python branching. The
functions made here carry their horizon as an attribute ``l.T``.

The pouring cost (the paper gives none)
---------------------------------------
The augmented state is ``x = [s_t, s_{t-1}, ...]``, newest first, with the rig
state ``s = [theta, r, dr, m]``: wrist angle (rad; 0 upright), grams remaining
to the target (target - scale reading; 100 at the start, 0 is the goal),
its change since the last step (g; negative while pouring) and grams in the
cup. Only the current state ``x[0:4]`` enters the cost: the older copies are
there for the dynamics and the policy to see through the scale's delay, and
they hold no information the cost should reward beyond what ``s_t`` holds.

``l(x, u, t)`` for t < T::

    running_l2 * r^2                                   keep pouring toward the target
  + action * |u|^2                                     smooth wrist motion
  + angle_limit * (relu(-theta)^2 + relu(theta - angle_max)^2)
  + w_t * (upright * theta^2 + settle * dr^2)          end window: back upright, flow stopped

and at t == T::

    final_l2 * r^2 + final_l1 * (sqrt(r^2 + final_l1_alpha^2) - final_l1_alpha)
  + upright * theta^2 + settle * dr^2
  + angle_limit * (...)

with the end-window ramp ``w_t = clip((t - (T - end_steps)) / end_steps, 0, 1)``.

Why these terms and weights (defaults in :class:`PouringCost`):

* The task is judged by the final error only, so the terminal term dominates.
  Quadratic (1/g^2) plus a pseudo-Huber term (10/g, smooth within ~2 g): the
  quadratic part alone has no pull left near 0 g, the L1-like part keeps a
  gradient of about 10 per gram there. A 10 g error costs ~182, a 5 g error
  ~59, a 1 g error ~3.4.
* The running term on r is small (1e-4/g^2: 1 per step at the full 100 g): it
  only breaks the tie between pouring early and late in favour of early, so the
  delayed scale has settled by T. A whole 50-step pour with typical running
  terms stays around 10-20, well under the cost of a 10 g error.
* The delayed scale means that the reading at T is stale while water is still
  falling or the cup is still tipped. Over the last ``end_steps`` steps
  (3 s at 2 Hz, longer than the 0.5-1 s delay plus the fall) and at T the cost
  asks for the cup upright (1/rad^2: ~1 per step at a pouring angle of 1 rad)
  and no flow (0.1/(g/step)^2: 10 at 10 g/step), so the pour ends before the
  horizon and the final reading is a settled one.
* The action penalty (0.1 (rad/s)^-2, so at most ~0.1 per step for |u| <= 1)
  keeps the wrist speed small where nothing else matters.
* Angles outside [0, angle_max] (the joint limits) are penalized (10/rad^2,
  one-sided quadratic): a fitted linear model extrapolates freely there and the
  optimizer must not exploit it.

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

import dataclasses
import math
from typing import Callable

from flax import struct
import jax
import jax.numpy as jnp
import numpy as np

Cost = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]

RIG_STATE_DIM = 4


@dataclasses.dataclass(frozen=True)
class PouringCost:
    """Weights of the pouring cost (see the module docstring for the reasoning).

    Units: grams (g), radians, rad/s; steps are control steps.
    """

    final_l2: float = 1.0  # 1/g^2 on grams remaining at T
    final_l1: float = 10.0  # 1/g, pseudo-Huber on grams remaining at T
    final_l1_alpha: float = 2.0  # g, where the pseudo-Huber term turns from quadratic to linear
    running_l2: float = 1e-4  # 1/g^2 per step on grams remaining
    upright: float = 1.0  # 1/rad^2 per step on the angle, end window and T
    settle: float = 0.1  # 1/(g/step)^2 on the change of grams remaining, end window and T
    end_steps: int = 6  # steps of the end window before T (0: terminal step only)
    action: float = 0.1  # (rad/s)^-2 per step on |u|^2
    angle_limit: float = 10.0  # 1/rad^2 per step outside [0, angle_max]
    angle_max: float = math.pi  # rad, upper joint limit

    def __post_init__(self):
        for name in ("final_l2", "final_l1", "running_l2", "upright", "settle", "action", "angle_limit"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
                raise ValueError(f"PouringCost.{name} must be a finite number >= 0, got {v!r}")
        for name in ("final_l1_alpha", "angle_max"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"PouringCost.{name} must be a finite number > 0, got {v!r}")
        if not isinstance(self.end_steps, int) or isinstance(self.end_steps, bool) or self.end_steps < 0:
            raise ValueError(f"PouringCost.end_steps must be an int >= 0, got {self.end_steps!r}")


def _check_horizon(T) -> int:
    if not isinstance(T, int) or isinstance(T, bool) or T < 1:
        raise ValueError(f"horizon T must be an int >= 1, got {T!r}")
    return T


def make_pouring_cost(params: PouringCost, T: int) -> Cost:
    """The pouring cost l(x: [dx], u: [du], t) -> scalar for horizon T (dx = 4 n)."""
    if not isinstance(params, PouringCost):
        raise ValueError(f"make_pouring_cost wants a PouringCost, got {type(params).__name__}")
    T = _check_horizon(T)
    p = params
    if p.end_steps > T:
        raise ValueError(f"PouringCost.end_steps = {p.end_steps} exceeds the horizon T = {T}")

    def l(x, u, t):
        if x.ndim != 1 or x.shape[0] < RIG_STATE_DIM or x.shape[0] % RIG_STATE_DIM:
            raise ValueError(f"pouring cost wants x: [4 n] (augmented rig state), got shape {x.shape}")
        if u.ndim != 1:
            raise ValueError(f"pouring cost wants u: [du], got shape {u.shape}")
        theta, r, dr = x[0], x[1], x[2]
        t = jnp.asarray(t)
        terminal = t == T
        limit = p.angle_limit * (jax.nn.relu(-theta) ** 2 + jax.nn.relu(theta - p.angle_max) ** 2)
        if p.end_steps > 0:
            w = jnp.clip((t - (T - p.end_steps)) / p.end_steps, 0.0, 1.0)
        else:
            w = jnp.where(terminal, 1.0, 0.0)
        end = w * (p.upright * theta**2 + p.settle * dr**2)
        final = p.final_l2 * r**2 + p.final_l1 * (jnp.sqrt(r**2 + p.final_l1_alpha**2) - p.final_l1_alpha)
        running = p.running_l2 * r**2 + p.action * jnp.sum(u**2)
        return limit + end + jnp.where(terminal, final, running)

    l.T = T
    return l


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


def total_cost(l: Cost, X: jax.Array, U: jax.Array) -> jax.Array:
    """sum_{t<T} l(X_t, U_t, t) + l(X_T, 0, T). X: [T+1, dx]; U: [T, du] -> scalar."""
    T, du = U.shape
    running = jax.vmap(l)(X[:-1], U, jnp.arange(T))
    return jnp.sum(running) + l(X[-1], jnp.zeros((du,), U.dtype), T)
