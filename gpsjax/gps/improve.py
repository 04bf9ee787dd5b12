"""improve: the dynamics fit and the inner loop (iLQG steps and policy fits) of one iteration.

Pure functions of a :class:`~gpsjax.gps.problem.Problem`, a GPSConfig and a GPSState,
all conditions at once (vmapped over the leading [N]).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from gpsjax.control.controller import LinearGaussianController, Trajectory
from gpsjax.control.cost import policy_deviation_cost, total_cost
from gpsjax.control.ilqg import ilqg_step
from gpsjax.dynamics import GMM, fit_dynamics_from_gmm, fit_prior_gmm, fit_shared_prior
from gpsjax.gps.config import GPSConfig
from gpsjax.gps.problem import Problem, rollout_cost
from gpsjax.gps.sample_step import sample_step, uses_sample_step
from gpsjax.gps.state import GPSState, fit_window, newest_rollouts, recent_mask
from gpsjax.policy import PolicyFitConfig, fit_policy, fit_policy_to_controllers

_ETA_BISECTION_STEPS = 10  # halves log eta's bracket (of [1e-2, 1e6] by default) to 2 %


def controller_training_points(traj: Trajectory, ctrl: LinearGaussianController, X_visited,
                               max_velocity: float, pi_old=None):
    """The policy's regression centres: the iLQG points and the visited states.

    traj: X [N, T+1, dx], U [N, T, du]; ctrl: K [N, T, du, dx], inv_cov [N, T, du, du];
    X_visited: [N, R, T, dx]. Returns (X_c [N (1+R), T, dx], U_c [N (1+R), T, du],
    K_c [N (1+R), T, du, dx], P_c [N (1+R), T, du, du]) with the labels
    U_c = u_hat + K (x - x_hat) clipped to +-max_velocity (the rig executes no more).
    With pi_old (x [dx], t -> u [du], the policy that collected the data; see
    GPSConfig.relative_labels) the labels are pi_old's own commands plus the controller's
    change to pi_old's linearization: U_c + pi_old(x) - pi_old(x_hat) - J (x - x_hat).
    """
    x_hat = traj.X[:, None, :-1]
    Xc = jnp.concatenate([x_hat, X_visited], axis=1)  # [N, 1+R, T, dx]
    Uc = traj.U[:, None] + jnp.einsum("ntux,nrtx->nrtu", ctrl.K, Xc - x_hat)
    if pi_old is not None:
        Uc = Uc + nonlinear_part(pi_old, traj.X[:, :-1], Xc)
    Uc = jnp.clip(Uc, -max_velocity, max_velocity)
    R1 = Xc.shape[1]
    rep = lambda a: jnp.broadcast_to(a[:, None], (a.shape[0], R1) + a.shape[1:]).reshape(
        (-1,) + a.shape[1:])
    flat = lambda a: a.reshape((-1,) + a.shape[2:])
    return flat(Xc), flat(Uc), rep(ctrl.K), rep(ctrl.inv_cov)


def linearize(pi, X):
    """pi's first-order expansion at one point per t: pi: (x [dx], t) -> [du]; X: [T, dx]
    -> (u [T, du], J [T, du, dx]) with u_t = pi(x_t, t) and J_t = d pi / dx at x_t."""
    return jax.vmap(lambda x, t: (pi(x, t), jax.jacfwd(lambda y: pi(y, t))(x)))(X, jnp.arange(X.shape[0]))


def nonlinear_part(pi, X_hat, X):
    """What pi's first-order expansion around x_hat_t misses at the points X:
    pi(x, t) - pi(x_hat_t, t) - J_t (x - x_hat_t), J_t = d pi / dx at x_hat_t.

    pi: (x [dx], t) -> [du]; X_hat: [N, T, dx]; X: [N, R, T, dx] -> [N, R, T, du]."""

    def one(xh, xs):  # xh [T, dx], xs [R, T, dx] -> [R, T, du]
        u0, J = linearize(pi, xh)
        ts = jnp.arange(xh.shape[0])
        return jax.vmap(lambda x: jax.vmap(pi)(x, ts) - u0 - jnp.einsum("tux,tx->tu", J, x - xh))(xs)

    return jax.vmap(one)(X_hat, X)


def fit_policy_step(params, opt_state, traj: Trajectory, ctrl: LinearGaussianController,
                    X_visited, key, config: PolicyFitConfig, max_velocity: float, pi_old=None):
    """The inner loop's policy fit: regress pi onto the controllers at their training points.

    traj: X [N, T+1, dx], U [N, T, du]; ctrl: K [N, T, du, dx], inv_cov [N, T, du, du];
    X_visited: [N, R, T, dx] (the newest rollouts' states, see controller_training_points)
    or None for the paper's set (the iLQG points and samples around them only); pi_old:
    see controller_training_points.
    -> (params, opt_state, metrics) as :func:`gpsjax.policy.fit_policy`.
    """
    if X_visited is None:
        return fit_policy_to_controllers(params, opt_state, traj, ctrl, key, config)
    Xc, Uc, Kc, Pc = controller_training_points(traj, ctrl, X_visited, max_velocity, pi_old)
    return fit_policy(params, opt_state, Xc, Uc, Kc, key, config, Pc if config.use_precision else None)


def fit_local_dynamics(X, U, valid, count, key, config: "GPSConfig", prior: GMM | None = None,
                       recent=None):
    """Every condition's dynamics: NIW on the newest `recent` rollouts (default fit_recent;
    see gpsjax.gps.state.fit_window), GMM prior on all kept.

    X: [N, M, T+1, dx], U: [N, M, T, du], valid: [N, M], count: [N]; recent: int or [N]; prior: the mixtures
    of the last fit (leading [N]; or one mixture with config.dynamics.shared_prior) to
    warm-start EM from, None for k-means++. With a shared prior the one mixture is fitted
    over the recent rollouts of all conditions.
    Returns (dynamics: LinearGaussianDynamics with a leading [N], the mixtures, EM
    iterations run: [N] (or [] shared)).
    """
    dyn = config.dynamics
    recent = recent_mask(valid, count, config.fit_recent if recent is None else recent)
    # exact_history: the state is history-stacked in blocks of dx / n, newest first
    block = X.shape[-1] // config.history if config.exact_history and config.history > 1 else None
    if dyn.shared_prior:
        gmm, _, iters = fit_shared_prior(X, U, recent, key, dyn, prior, block)
        fit = lambda X, U, r: fit_dynamics_from_gmm(X, U, r, gmm, dyn, block)
        return jax.vmap(fit)(X, U, recent), gmm, iters

    def one(X, U, v, r, k, p):
        gmm, _, iters = fit_prior_gmm(X, U, v, k, dyn, p, block)
        return fit_dynamics_from_gmm(X, U, r, gmm, dyn, block), gmm, iters

    keys = jax.random.split(key, X.shape[0])
    if prior is None:
        return jax.vmap(lambda *a: one(*a, None))(X, U, valid, recent, keys)
    return jax.vmap(one)(X, U, valid, recent, keys, prior)



def fit_dynamics(config: GPSConfig, state: GPSState, key):
    """The iteration's dynamics fit on state's rollouts -> (dynamics, prior mixtures, EM
    iterations): see fit_local_dynamics (warm-started from state.prior when
    config.warm_start_prior)."""
    warm = state.prior if config.warm_start_prior else None
    window = fit_window(config, state.count, state.held_since)
    return fit_local_dynamics(state.X, state.U, state.valid, state.count, key, config, warm, window)


def _kl_to(config: GPSConfig, pi_old, ref):
    """The KL to pi_old linearized around ref (the step's expansion point; Gauss-Newton, as
    the eta term's cost): tr -> mean_t ||u_t - pi_lin(x_t)||^2 / (2 explore_std^2) with
    pi_lin(x) = pi_old(x_hat) + J (x - x_hat). It is what the eta term bounds: as eta grows
    iLQG's step goes to pi_lin and this to 0, whatever the model's forecast does (with the
    network itself, a forecast that leaves x_hat keeps it large)."""
    u_hat, J = linearize(pi_old, ref.X[:-1])

    def kl(tr):
        lin = u_hat + jnp.einsum("tux,tx->tu", J, tr.X[:-1] - ref.X[:-1])
        return jnp.mean(jnp.sum((tr.U - lin) ** 2, -1)) / (2.0 * config.explore_std**2)

    return kl


def state_deviation_cost(l, X_ref, inv_var, weight):
    """l(x, u, t) + weight * sum_i (x_i - X_ref[t, i])^2 inv_var[t, i]: a trust region in the
    states, around X_ref: [T+1, dx] (the fitted rollouts' mean) in units of their spread
    (inv_var: [T+1, dx], state_inv_var); weight: scalar (may be traced)."""

    def l_x(x, u, t):
        dev = x - X_ref[t]
        return l(x, u, t) + weight * jnp.sum(dev**2 * inv_var[t])

    return l_x


def state_inv_var(X, floor: float = 1e-2):
    """X: [R, T+1, dx] the fitted rollouts -> [T+1, dx]: 1 / their variance at each t, the
    variance floored at `floor` times the dimension's variance over all t (a state that the
    rollouts share exactly at some t, as x_0's history, is not pinned there)."""
    var_t = jnp.var(X, axis=0)
    pooled = jnp.var(X.reshape(-1, X.shape[-1]), axis=0)
    return 1.0 / jnp.maximum(var_t, floor * pooled + 1e-12)


def _ilqg(problem: Problem, config: GPSConfig, pi_old, pi, d, tr, lam, eta, ref=None):
    """One iLQG step of one condition on l + lam ||u - pi||^2 + eta ||u - pi_old||^2 (with
    ref = (X_ref, inv_var) and config.state_trust > 0, + eta state_trust explore_std^2
    ||x - X_ref||^2 in units of the fitted spread: see GPSConfig.state_trust)."""
    anchored = policy_deviation_cost(problem.cost, pi_old, eta, problem.T)
    if ref is not None and config.state_trust > 0:
        anchored = state_deviation_cost(anchored, *ref, eta * config.state_trust * config.explore_std**2)
    return ilqg_step(d, anchored, tr, pi, lam, config.ilqg)


def _bounded_step(problem: Problem, config: GPSConfig, pi_old, pi, d, tr, lam, bound):
    """The iLQG step with the smallest eta in [eta_min, eta_max] whose trajectory's KL to
    pi_old is within bound (bisection in log eta; KL falls as eta grows); eta_max when
    none is.

    One loop of B + 3 iLQG steps, B = _ETA_BISECTION_STEPS: the bisection's B midpoints,
    then eta_min (whose KL decides whether the bound is active), eta_max (the model's own
    forecast of staying with pi_old: the predicted improvement compares two forecasts of
    one model) and last the step at the chosen eta, which the loop keeps. The step is traced
    once, in the loop's body (its trace is most of the KL rule's compile)."""
    B = _ETA_BISECTION_STEPS
    kl = _kl_to(config, pi_old, tr)
    step = lambda eta: _ilqg(problem, config, pi_old, pi, d, tr, lam, eta)
    lo0 = jnp.log(config.eta_min)

    def body(i, c):
        lo, hi, min_ok, stay_cost, eta, kept = c
        mid = 0.5 * (lo + hi)
        chosen = jnp.where(min_ok, config.eta_min, jnp.exp(hi))  # (at i = B + 2)
        eta_i = jnp.where(i < B, jnp.exp(mid), jnp.where(i == B, jnp.exp(lo0),
                                                          jnp.where(i == B + 1, config.eta_max, chosen)))
        result = step(eta_i)
        planned = result[0]
        k = kl(planned)
        over = k > bound
        lo, hi = jnp.where((i < B) & over, mid, lo), jnp.where((i < B) & ~over, mid, hi)
        min_ok = jnp.where(i == B, k <= bound, min_ok)
        stay_cost = jnp.where(i == B + 1, total_cost(problem.cost, planned.X, planned.U), stay_cost)
        last = i == B + 2
        kept = jax.tree.map(lambda a, b: jnp.where(last, a, b), result, kept)
        return lo, hi, min_ok, stay_cost, jnp.where(last, eta_i, eta), kept

    # the carries start from the bound (a zero computed from it: batched like the body's
    # outputs under vmap, so the loop is batched once, not found batched after a first pass);
    # from isnan(bound), as gpsjax.dynamics.gmm._em's, so a NaN bound (a NaN step multiplier)
    # leaves the bracket at [eta_min, eta_max] instead of making it NaN
    zero = 0.0 * jnp.isnan(bound).astype(tr.X.dtype)
    zeros = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype) + zero.astype(a.dtype), jax.eval_shape(step, lo0))
    init = (lo0 + zero, jnp.log(config.eta_max) + zero, zero > 0, zero, lo0 + zero, zeros)
    _, _, _, stay_cost, eta, (tr, ctrl, info) = jax.lax.fori_loop(0, B + 3, body, init)
    return tr, ctrl, {**info, "eta": eta, "kl": kl(tr), "model_cost_old": stay_cost}


def _eta_step(problem: Problem, config: GPSConfig, pi_old, pi, d, tr, lam, eta, ref=None):
    """The legacy rule's iLQG step at the trust-region weight eta."""
    old = total_cost(problem.cost, tr.X, tr.U)  # the nominal's (the old policy's rollout)
    kl = _kl_to(config, pi_old, tr)
    tr, ctrl, info = _ilqg(problem, config, pi_old, pi, d, tr, lam, eta, ref)
    return tr, ctrl, {**info, "eta": eta, "kl": kl(tr), "model_cost_old": old}


def inner_loop(problem: Problem, config: GPSConfig, state: GPSState, dynamics, key):
    """inner_steps x (iLQG step on every condition, one policy fit)
    -> (trajectory, controller, params, opt_state, infos, fits), infos and fits stacked
    over the inner steps."""
    R = config.policy_rollouts
    X_visited = newest_rollouts(state.X, state.count, R)[:, :, :-1] if R else None
    apply = problem.policy.apply
    pi_old = lambda x, t: apply(state.params, x)
    ref = None  # the state trust region (legacy rule): around the fitted rollouts' mean, in
    # units of their spread (around the nominal, one draw's rollout, the plans had to copy its
    # delayed readings: RESULTS.md)
    if config.state_trust > 0 and config.step_rule == "legacy":  # (the fit_recent newest,
        # also under fit_held: the window's size must be static here)
        window = newest_rollouts(state.X, state.count, config.fit_recent)  # [N, R, T+1, dx]
        ref = (jnp.mean(window, axis=1), jax.vmap(state_inv_var)(window))

    def inner(carry, inp):
        traj, params, opt_state = carry
        j, k = inp
        pi = lambda x, t: apply(params, x)
        if config.step_rule == "kl":
            bound = config.kl_step * state.step_mult
            step = lambda d, tr, lam, b: _bounded_step(problem, config, pi_old, pi, d, tr, lam, b)
            traj, ctrl, info = jax.vmap(step)(dynamics, traj, state.lam, bound)
        else:  # (ref None: vmap passes it through)
            step = lambda d, tr, lam, eta, rf: _eta_step(problem, config, pi_old, pi, d, tr, lam, eta, rf)
            traj, ctrl, info = jax.vmap(step)(dynamics, traj, state.lam, state.eta, ref)
        params, opt_state, fit = fit_policy_step(params, opt_state, traj, ctrl, X_visited, k,
                                                 config.policy_fit, problem.max_command,
                                                 pi_old if config.relative_labels else None)
        return (traj, params, opt_state), (ctrl, info, fit)

    (traj, params, opt_state), (ctrls, infos, fits) = jax.lax.scan(
        inner, (state.nominal, state.params, state.opt_state),
        (jnp.arange(config.inner_steps), jax.random.split(key, config.inner_steps)))
    ctrl = jax.tree.map(lambda a: a[-1], ctrls)
    return traj, ctrl, params, opt_state, infos, fits


class Improvement(NamedTuple):
    """improve's result: the dynamics fit (dynamics, prior, em_iterations: [N]), the last
    inner step's trajectory and controller, the fitted policy (params, opt_state), the
    inner steps' stacked infos and fits, predicted_improvement: [N] (of the task cost, under
    the model, for the model-based candidate), and sample_step: [] whether the candidate is
    the sample-based step instead (GPSConfig.sample_step_after; its fit is then the last
    of fits)."""

    dynamics: Any
    prior: Any
    em_iterations: Any
    trajectory: Trajectory
    controller: LinearGaussianController
    params: Any
    opt_state: Any
    infos: dict
    fits: dict
    predicted_improvement: jax.Array
    sample_step: Any = False  # [] whether params is the sample-based step's (model-based: False)


def improve(problem: Problem, config: GPSConfig, state: GPSState, k_dyn, k_fit) -> Improvement:
    """The dynamics fit (key k_dyn) and the inner loop (key k_fit) from state."""
    dynamics, prior, em_iterations = fit_dynamics(config, state, k_dyn)
    traj, ctrl, params, opt_state, infos, fits = inner_loop(problem, config, state, dynamics, k_fit)
    # kl: the model's forecast for pi_old against its forecast for the step; legacy:
    # the nominal rollout's cost against the forecast
    predicted = infos["model_cost_old"][0] - rollout_cost(problem, traj.X[:, None], traj.U[:, None])[:, 0]
    imp = Improvement(dynamics, prior, em_iterations, traj, ctrl, params, opt_state, infos, fits,
                      predicted)
    return with_sample_step(problem, config, state, imp, jax.random.fold_in(k_fit, 1))


def with_sample_step(problem: Problem, config: GPSConfig, state: GPSState, imp: Improvement, key):
    """imp with the sample-based candidate in place of the model-based one where
    uses_sample_step (see GPSConfig.sample_step_after); imp itself when that is off."""
    if config.sample_step_after == 0:
        return imp
    use = uses_sample_step(config, state)
    params, opt_state, fit, _ = sample_step(problem, config, state, key)
    pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(use, x, y), a, b)
    fits = jax.tree.map(lambda a, b: a.at[-1].set(jnp.where(use, b, a[-1])), imp.fits, fit)
    return imp._replace(params=pick(params, imp.params), opt_state=pick(opt_state, imp.opt_state),
                        fits=fits, sample_step=use)
