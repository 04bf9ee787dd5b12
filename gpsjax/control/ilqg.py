"""iLQG over time-varying linear-Gaussian dynamics: backward pass, forward pass, one step.

Deviation form around a nominal trajectory (X, U): with dx_t = x_t - X_t and
du_t = u_t - U_t, the model gives

    dx_{t+1} = Fx_t dx_t + Fu_t du_t + d_t,   d_t = F_t [X_t; U_t] + f_t - X_{t+1},

where the defect d_t is zero when the nominal was produced by the model and
not otherwise (a rollout on the rig, a trajectory under last iteration's
model). Keeping d_t (and dx_0 = x0_mean - X_0) makes the backward pass exact
on linear-quadratic problems: one step with alpha = 1 lands on the optimum.
The gains do not depend on Sigma or x0_cov (certainty equivalence of LQG); the
forward pass follows the model's mean.

Q-function at t, with V_{t+1}(dx) = v + Vx.dx + 1/2 dx' Vxx dx and g = Vx + Vxx d:

    Qx  = lx  + Fx' g          Qu  = lu  + Fu' g
    Qxx = lxx + Fx' Vxx Fx     Quu = luu + Fu' Vxx Fu     Qux = lux + Fu' Vxx Fx
    k = -(Quu + reg I)^-1 Qu,  K = -(Quu + reg I)^-1 Qux

and the value of that (possibly regularized) policy under the quadratic model
(Tassa et al. 2012, eq. 11, with the unregularized Quu, so that V is the exact
model cost-to-go of the gains actually returned).

Regularization is Levenberg-Marquardt on Quu: if any Cholesky factor of
Quu + reg I is not finite, reg grows (x reg_factor, at least reg_min) and the
whole pass is redone inside the compiled program, at most ``max_tries`` passes
in all (the retries' regs are known in advance, so they run side by side, and
batched only on the lanes that need them: gpsjax.control.lanes). If every try
fails, the gains are zero, Q_uu is the identity and ``ok`` is False: the caller
gets no NaN.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

from flax import struct
import jax
import jax.numpy as jnp

from gpsjax.config import check_ints, check_numbers
from gpsjax.control import linalg
from gpsjax.control.controller import LinearGaussianController, Trajectory, controller_from_precision
from gpsjax.control.cost import Cost, QuadraticCost, policy_deviation_cost, quadratize, summed_stages, total_cost
from gpsjax.control.lanes import only_where
from gpsjax.dynamics.linear_gaussian import LinearGaussianDynamics

Step = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]

STATUS_OK = 0  # Quu + reg_init I was positive definite everywhere
STATUS_REGULARIZED = 1  # succeeded after raising reg
STATUS_FAILED = 2  # every try failed: zero gains


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclasses.dataclass(frozen=True)
class ILQGConfig:
    """Settings of one iLQG step (hashable: usable as a static jit argument).

    reg_init: reg of the first try (0: plain Newton step on an LQ problem).
    reg_min: the smallest reg after a failed try (reg_init may be 0).
    reg_factor: reg multiplier after a failed try (> 1).
    reg_max: reg never exceeds this; a failure at reg_max ends the retries.
    max_tries: at most this many backward passes per step.
    alphas: step sizes tried by the line search (vmapped), the one with the
        lowest total cost wins. 0 keeps the nominal controls and re-tracks the
        nominal with the new gains, so the step never makes the cost worse
        (under the simulator used) when the nominal is consistent with it.
    """

    reg_init: float = 0.0
    reg_min: float = 1e-6
    reg_factor: float = 10.0
    reg_max: float = 1e10
    max_tries: int = 12
    alphas: tuple[float, ...] = (1.0, 0.5, 0.25, 0.1, 0.03, 0.01, 0.0)

    def __post_init__(self):
        check_numbers(self, ("reg_init",), positive=False)
        check_numbers(self, ("reg_min", "reg_factor", "reg_max"))
        check_ints(self, ("max_tries",))
        if not self.reg_factor > 1:
            raise ValueError(f"reg_factor={self.reg_factor!r}: must be > 1")
        if not self.reg_max >= max(self.reg_min, self.reg_init):
            raise ValueError(f"reg_max={self.reg_max!r}: must be >= reg_min and reg_init")
        if not isinstance(self.alphas, tuple) or not self.alphas or not all(
                _is_num(a) and a >= 0 for a in self.alphas):
            raise ValueError(f"alphas={self.alphas!r}: must be a non-empty tuple of finite numbers >= 0")


@struct.dataclass
class BackwardPass:
    """Result of backward_pass.

    K: [T, du, dx] feedback gains (the paper's L_t); k: [T, du] feedforward, in
    deviation form (du_t = k_t + K_t dx_t); Vx: [T+1, dx], Vxx: [T+1, dx, dx],
    v: [T+1] the model cost-to-go V_t(dx) = v_t + Vx_t.dx + 1/2 dx'Vxx_t dx of the
    new controller (v_t includes the nominal's cost); Q_uu: [T, du, du] the
    factored Quu + reg I; dV: [2] (sum k'Qu, sum 1/2 k'Quu k), the classic
    alpha dV[0] + alpha^2 dV[1] predicted change for consistent nominals;
    expected_improvement: [] nominal cost - V_0(x0_mean - X_0), the predicted
    decrease at alpha = 1; ok: [] bool; reg: [] the reg used (last tried if
    not ok); tries: [] int; status: [] STATUS_*.
    """

    K: jax.Array
    k: jax.Array
    Vx: jax.Array
    Vxx: jax.Array
    v: jax.Array
    Q_uu: jax.Array
    dV: jax.Array
    expected_improvement: jax.Array
    ok: jax.Array
    reg: jax.Array
    tries: jax.Array
    status: jax.Array


def _check(dynamics: LinearGaussianDynamics, X: jax.Array, U: jax.Array) -> tuple[int, int, int]:
    if X.ndim != 2 or U.ndim != 2 or X.shape[0] != U.shape[0] + 1:
        raise ValueError(f"trajectory wants X: [T+1, dx], U: [T, du]; got X {X.shape}, U {U.shape}")
    T, du = U.shape
    dx = X.shape[1]
    F, f = dynamics.F, dynamics.f
    if F.shape != (T, dx, dx + du) or f.shape != (T, dx) or dynamics.x0_mean.shape != (dx,):
        raise ValueError(
            f"dynamics want F: {(T, dx, dx + du)}, f: {(T, dx)}, x0_mean: {(dx,)} for X {X.shape}, U {U.shape}; "
            f"got F {F.shape}, f {f.shape}, x0_mean {dynamics.x0_mean.shape}"
        )
    return T, dx, du


def _sym(A):
    return 0.5 * (A + jnp.swapaxes(A, -1, -2))


def _backward_once(dynamics: LinearGaussianDynamics, qc: QuadraticCost, reg) -> BackwardPass:
    X, U = qc.X, qc.U
    T, du = U.shape
    dx = X.shape[1]
    F = dynamics.F
    d = jnp.einsum("txz,tz->tx", F, jnp.concatenate([X[:-1], U], axis=1)) + dynamics.f - X[1:]
    I_u = jnp.eye(du, dtype=F.dtype)

    def step(carry, inp):
        Vx, Vxx, v = carry
        F_t, d_t, l_t, lx, lu, lxx, luu, lux = inp
        Fx, Fu = F_t[:, :dx], F_t[:, dx:]
        g = Vx + Vxx @ d_t
        Qx = lx + Fx.T @ g
        Qu = lu + Fu.T @ g
        Qxx = lxx + Fx.T @ Vxx @ Fx
        Quu = _sym(luu + Fu.T @ Vxx @ Fu)
        Qux = lux + Fu.T @ Vxx @ Fx
        q = l_t + v + Vx @ d_t + 0.5 * d_t @ Vxx @ d_t
        Quu_reg = Quu + reg * I_u
        L = linalg.cholesky(Quu_reg)
        kK = -linalg.cho_solve(L, jnp.concatenate([Qu[:, None], Qux], axis=1))
        k, K = kK[:, 0], kK[:, 1:]
        Vx_new = Qx + K.T @ Quu @ k + K.T @ Qu + Qux.T @ k
        Vxx_new = _sym(Qxx + K.T @ Quu @ K + K.T @ Qux + Qux.T @ K)
        dv1 = k @ Qu
        dv2 = 0.5 * k @ Quu @ k
        v_new = q + dv1 + dv2
        fin = jnp.all(jnp.isfinite(L))
        return (Vx_new, Vxx_new, v_new), (K, k, Vx_new, Vxx_new, v_new, Quu_reg, dv1, dv2, fin)

    init = (qc.lx[T], qc.lxx[T], qc.l[T])
    inputs = (F, d, qc.l[:T], qc.lx[:T], qc.lu, qc.lxx[:T], qc.luu, qc.lux)
    _, (K, k, Vx, Vxx, v, Quu, dv1, dv2, fin) = jax.lax.scan(step, init, inputs, reverse=True)
    Vx = jnp.concatenate([Vx, qc.lx[T:]], axis=0)
    Vxx = jnp.concatenate([Vxx, qc.lxx[T:]], axis=0)
    v = jnp.concatenate([v, qc.l[T:]], axis=0)
    dx0 = dynamics.x0_mean - X[0]
    V0 = v[0] + Vx[0] @ dx0 + 0.5 * dx0 @ Vxx[0] @ dx0
    expected = jnp.sum(qc.l) - V0
    ok = jnp.all(fin) & jnp.all(jnp.isfinite(K)) & jnp.all(jnp.isfinite(k)) & jnp.isfinite(V0)
    ok = ok & jnp.all(jnp.isfinite(Vxx[0]))
    zero = jnp.zeros((), jnp.int32)
    return BackwardPass(
        K=K, k=k, Vx=Vx, Vxx=Vxx, v=v, Q_uu=Quu, dV=jnp.stack([jnp.sum(dv1), jnp.sum(dv2)]),
        expected_improvement=expected, ok=ok, reg=jnp.asarray(reg, F.dtype), tries=zero, status=zero,
    )


def _retries(dynamics: LinearGaussianDynamics, qc: QuadraticCost, reg0, config: ILQGConfig):
    """(the pass that ends the retries after a failed first try at reg0, the tries in all).

    Try i >= 1 uses reg_i = min(max(reg_{i-1} reg_factor, reg_min), reg_max); the tries end at
    the first that succeeds, at a failure at reg_max, or at max_tries. The regs do not depend on
    the passes, so all max_tries - 1 of them run at once (vmapped) and the first that ends the
    tries is taken: what a loop of tries would return, in one pass's depth (and max_tries - 1
    passes' memory per lane retried)."""
    grow = lambda r, _: (jnp.minimum(jnp.maximum(r * config.reg_factor, config.reg_min), config.reg_max),) * 2
    _, regs = jax.lax.scan(grow, reg0, None, length=config.max_tries - 1)
    res = jax.vmap(lambda r: _backward_once(dynamics, qc, r))(regs)
    ends = (res.ok | (regs >= config.reg_max)).at[-1].set(True)
    i = jnp.argmax(ends)
    return jax.tree.map(lambda a: a[i], res), (i + 2).astype(jnp.int32)


def backward_pass(
    dynamics: LinearGaussianDynamics,
    quadratic_cost: QuadraticCost,
    reg=None,
    config: ILQGConfig = ILQGConfig(),
) -> BackwardPass:
    """iLQG backward pass (lax.scan, reverse) around quadratic_cost's (X, U).

    dynamics: F [T, dx, dx+du], f [T, dx], x0_mean [dx]; quadratic_cost: the
    expansion of the cost around X [T+1, dx], U [T, du]; reg: the first try's
    regularization (default config.reg_init; may be traced, e.g. carried over
    from the last step). Retries with larger reg as described in the module
    docstring; see BackwardPass for the outputs.
    """
    qc = quadratic_cost
    _check(dynamics, qc.X, qc.U)
    dtype = dynamics.F.dtype
    reg0 = jnp.asarray(config.reg_init if reg is None else reg, dtype)

    first = _backward_once(dynamics, qc, reg0)
    # a failed first try is retried only where it can be (reg below reg_max, tries left), and
    # the retries run on those lanes alone (gpsjax.control.lanes): batched, a loop of them ran
    # every lane through all max_tries passes whenever one lane of the batch failed them all
    res, tries = first, jnp.ones((), jnp.int32)
    if config.max_tries > 1:
        res, tries = only_where((~first.ok) & (reg0 < config.reg_max), lambda a: _retries(*a, config),
                                (dynamics, qc, reg0), (res, tries))

    ok = res.ok
    T, du = qc.U.shape
    keep = lambda a: jnp.where(ok, a, jnp.zeros_like(a))
    eye = jnp.broadcast_to(jnp.eye(du, dtype=dtype), (T, du, du))
    status = jnp.where(ok, jnp.where(res.reg > reg0, STATUS_REGULARIZED, STATUS_OK), STATUS_FAILED)
    return BackwardPass(
        K=keep(res.K), k=keep(res.k), Vx=keep(res.Vx), Vxx=keep(res.Vxx), v=keep(res.v),
        Q_uu=jnp.where(ok, res.Q_uu, eye), dV=keep(res.dV),
        expected_improvement=keep(res.expected_improvement), ok=ok, reg=res.reg, tries=tries,
        status=status.astype(jnp.int32),
    )


def model_step(dynamics: LinearGaussianDynamics) -> Step:
    """The model's mean dynamics as a step function (x: [dx], u: [du], t) -> [dx]."""

    def step(x, u, t):
        return dynamics.F[t] @ jnp.concatenate([x, u]) + dynamics.f[t]

    return step


def rollout(step: Step, x0: jax.Array, trajectory: Trajectory, K: jax.Array, k: jax.Array, alpha) -> Trajectory:
    """Run u_t = U_t + alpha k_t + K_t (x_t - X_t) through step from x0 (lax.scan).

    step(x: [dx], u: [du], t) -> [dx]; x0: [dx]; trajectory: X [T+1, dx],
    U [T, du]; K: [T, du, dx]; k: [T, du]; alpha: scalar.
    """
    X, U = trajectory.X, trajectory.U
    T = U.shape[0]

    def body(x, inp):
        t, X_t, U_t, K_t, k_t = inp
        u = U_t + alpha * k_t + K_t @ (x - X_t)
        return step(x, u, t), (x, u)

    xT, (Xs, Us) = jax.lax.scan(body, x0, (jnp.arange(T), X[:-1], U, K, k))
    return Trajectory(X=jnp.concatenate([Xs, xT[None]], axis=0), U=Us)


def forward_pass(
    dynamics: LinearGaussianDynamics, trajectory: Trajectory, K: jax.Array, k: jax.Array, alpha=1.0
) -> Trajectory:
    """New nominal under the model's mean from x0_mean: u_t = U_t + alpha k_t + K_t (x_t - X_t).

    trajectory: X [T+1, dx], U [T, du]; K: [T, du, dx]; k: [T, du] -> Trajectory.
    """
    _check(dynamics, trajectory.X, trajectory.U)
    return rollout(model_step(dynamics), dynamics.x0_mean, trajectory, K, k, alpha)


def line_search(
    step: Step, x0: jax.Array, cost: Cost, trajectory: Trajectory, K: jax.Array, k: jax.Array,
    alphas: tuple[float, ...],
) -> tuple[Trajectory, jax.Array, jax.Array]:
    """Roll out every alpha at once (vmap) and keep the lowest total cost.

    Returns (trajectory, alpha: [], costs: [len(alphas)]); non-finite costs lose.
    """
    a = jnp.asarray(alphas, dtype=trajectory.U.dtype)
    trajs = jax.vmap(lambda al: rollout(step, x0, trajectory, K, k, al))(a)
    costs = jax.vmap(lambda tr: total_cost(cost, tr.X, tr.U))(trajs)
    costs = jnp.where(jnp.isfinite(costs), costs, jnp.inf)
    i = jnp.argmin(costs)
    return jax.tree.map(lambda z: z[i], trajs), a[i], costs


def _quadratic_change(qc: QuadraticCost, traj: Trajectory) -> jax.Array:
    """Change of the quadratic cost model from (X, U) to traj. -> scalar."""
    dX = traj.X - qc.X
    dU = traj.U - qc.U
    T = qc.U.shape[0]
    lin = jnp.sum(qc.lx * dX) + jnp.sum(qc.lu * dU)
    quad = 0.5 * jnp.einsum("ti,tij,tj->", dX, qc.lxx, dX) + 0.5 * jnp.einsum("ti,tij,tj->", dU, qc.luu, dU)
    cross = jnp.einsum("ti,tij,tj->", dU, qc.lux, dX[:T])
    return lin + quad + cross


def ilqg_step(
    dynamics: LinearGaussianDynamics,
    cost_fn: Cost,
    trajectory: Trajectory,
    policy=None,
    lam=0.0,
    config: ILQGConfig = ILQGConfig(),
    *,
    reg=None,
    step_fn: Step | None = None,
) -> tuple[Trajectory, LinearGaussianController, dict]:
    """One iLQG step on one condition: expand l*, backward pass, line-searched forward pass.

    dynamics: LinearGaussianDynamics (F [T, dx, dx+du], f [T, dx], x0_mean [dx]);
    cost_fn: l(x, u, t) with t == T terminal; trajectory: X [T+1, dx], U [T, du],
    the nominal to expand around; policy: pi(x: [dx], t) -> [du] or None; lam:
    weight of lam ||u - pi(x, t)||^2; reg: first regularization (default
    config.reg_init); step_fn: (x, u, t) -> x_next used by the line search in
    place of the model's mean (e.g. known true dynamics), starting from
    dynamics.x0_mean.

    Returns (trajectory, controller, info). The controller is
    u ~ N(K_t x + k_t, Q_uu_t^-1) around the new trajectory (the GPS codes'
    choice of covariance; Q_uu is the regularized one that was factored). If
    the backward pass failed, the nominal is returned with zero gains, cov I.
    info (scalars): cost_before, cost_after (total l* of the nominal and of
    the result, under the simulator used), expected_improvement (decrease of
    the quadratic model along the model's forward pass at the chosen alpha),
    alpha, reg, tries, ok, status; line_search_costs: [len(config.alphas)].
    Batch over conditions with jax.vmap (dynamics and trajectory batched).
    """
    if not isinstance(config, ILQGConfig):
        raise ValueError(f"ilqg_step wants config: ILQGConfig, got {type(config).__name__}")
    X, U = trajectory.X, trajectory.U
    T, dx, du = _check(dynamics, X, U)
    l_star = cost_fn if policy is None else policy_deviation_cost(cost_fn, policy, lam, T)
    qc = quadratize(l_star, X, U)
    bp = backward_pass(dynamics, qc, reg=reg, config=config)
    step = model_step(dynamics) if step_fn is None else step_fn
    new, alpha, costs = line_search(step, dynamics.x0_mean, l_star, trajectory, bp.K, bp.k, config.alphas)
    ok = bp.ok
    new = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, trajectory)
    alpha = jnp.where(ok, alpha, 0.0)
    model_new = forward_pass(dynamics, trajectory, bp.K, bp.k, alpha)
    cost_before = summed_stages(qc.l)  # total_cost(l_star, X, U), from the expansion's values
    cost_after = jnp.where(ok, jnp.min(costs), cost_before)
    ctrl = controller_from_precision(new, bp.K, bp.Q_uu)
    info = dict(
        cost_before=cost_before,
        cost_after=cost_after,
        expected_improvement=jnp.where(ok, -_quadratic_change(qc, model_new), 0.0),
        alpha=alpha,
        reg=bp.reg,
        tries=bp.tries,
        ok=ok,
        status=bp.status,
        line_search_costs=costs,
    )
    return new, ctrl, info
