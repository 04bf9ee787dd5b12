"""Guided policy search with delayed sensing: the GPS state, its init, and one iteration.

One iteration (the paper's section 3.2), for all conditions at once:

1. fit the time-varying linear-Gaussian dynamics of every condition from its
   rollouts so far (NIW posterior per timestep, GMM prior);
2. ``inner_steps`` times: one iLQG step on every condition with the cost
   ``l(x, u) + lam ||u - pi(x)||^2 + eta_c ||u - pi_old(x)||^2`` (pi_old: the
   policy that collected the data; eta_c a per-condition trust region), then one
   fit of the policy pi to all conditions' controllers, at their trajectory points
   and at the states the newest rollouts visited;
3. roll the new policy out on the rig from every condition's start (one
   noise-free evaluation rollout and ``samples_per_iteration`` with exploration
   noise) and the old one noise-free under the same rig keys; keep the new
   policy only if its summed cost is not higher (``reject_worse``), adapt eta_c,
   and add all the rollouts to the data.

``make_gps(config, rollout_fn, fills)`` returns ``(init, iteration, evaluate)``,
pure functions of a key and of a `GPSState`: ``jax.jit(iteration)`` is the one
compiled program per GPS iteration, and ``jax.vmap`` of both runs many seeds
in one program (purejaxrl's pattern).

The rig comes in only through ``rollout_fn(policy, carry0, fill, key) ->
rollout`` with ``rollout.S: [T+1, 4]`` (observations), ``rollout.U: [T, du]``
and ``rollout.error`` (true grams poured minus the target, used for reporting
only, never by the learner), where ``policy(carry, s, t, key) -> (carry, u)``.
It is vmapped over lanes whose policies have traced parameters and noise
scales. `gpsjax.rig.rig.rollout` is one; a real robot can stand in behind
``jax.pure_callback`` without touching the algorithm.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from gpsjax import health, history
from gpsjax.config import check_bools, check_instances, check_ints, check_numbers
from gpsjax.control.controller import LinearGaussianController, Trajectory, controller_mean
from gpsjax.control.cost import PouringCost, make_pouring_cost, policy_deviation_cost, total_cost
from gpsjax.control.ilqg import ILQGConfig, ilqg_step
from gpsjax.control.pid import PID
from gpsjax.dynamics import (GMM, DynamicsConfig, LinearGaussianDynamics, fit_dynamics_from_gmm,
                             fit_prior_gmm, fit_shared_prior)
from gpsjax.policy import (PolicyFitConfig, PolicyParams, fit_policy, fit_policy_to_controllers,
                           init_opt_state, init_policy, policy_apply, regress_policy)


@dataclasses.dataclass(frozen=True)
class GPSConfig:
    """The algorithm's settings (the task and the rig are configured apart).

    inner_steps: iLQG step + policy fit pairs per iteration (the paper: 10).
    lam: the weight of the paper's policy term lam ||u - pi(x)||^2 (rad/s)^-2, which
        pulls every iLQG step toward the policy as the inner loop refits it.
    eta, eta_min, eta_max, eta_factor: the trust region, per condition: the weight of
        eta_c ||u - pi_old(x)||^2, where pi_old is the policy that collected the
        data (frozen for the iteration). For policies with one shared covariance
        this is the KL divergence to the old policy, MDGPS's step constraint. The
        lam term alone does not bound a step: pi moves with the trajectory over the
        inner steps, so the pair can walk far from where the model was fitted.
        eta_c shrinks by eta_factor after an accepted iteration in which condition c's
        rollout cost fell and grows by eta_factor otherwise (symmetric: near the optimum the
        comparisons are coin flips, and an asymmetric rule ratchets eta_c to its cap,
        where learning stops). Most iterations are still rejected (the policy fit's own
        noise makes a tiny step worse about as often as better), so eta_c spends most
        of a run at eta_max: its value sets the step size late in a run. 1e3 rather
        than 1e4: with 5 seeds on the CPU, 4 rather than 3 had all 10 conditions
        within 10 g by iteration 33 (RESULTS.md; one run each, a small sample). Old and new policy are
        rolled out with the same rig keys (the same scale delay and noise), so the
        comparison measures the policies, not the draw of the delay.
    reject_worse: keep the old policy when the new one's summed cost over all
        conditions (same rig keys) is higher; the step is retried next iteration
        with the larger eta_c and the new rollouts as extra data. Without it one bad
        step can tip every condition into never pouring, where the local models
        see no flow and give no way back.
    initial_rollouts: noisy PID rollouts per condition that seed the data.
    pid_noise: their exploration noise (rad/s).
    samples_per_iteration: noisy policy rollouts per condition and iteration,
        beside the noise-free evaluation rollout (also kept as data).
    explore_std: their exploration noise (rad/s).
    max_rollouts: rollouts kept per condition; the oldest go first.
    warm_start_prior: start each iteration's EM from the last iteration's mixture (it
        changes little: a sixth of the buffer is new), not from k-means++; with
        DynamicsConfig.em_tol it then stops after a few iterations instead of em_iters.
    fit_recent: how many of a condition's newest rollouts the per-timestep NIW fits
        use; the GMM prior is fitted over all that are kept. A time-varying
        linear model is only valid near the trajectory it linearizes; old rollouts
        of other controllers visit other states at the same t and would blur it
        (cbfinn/gps fits the current samples with the prior over a buffer, too).
    """

    history: int = 4
    inner_steps: int = 10
    lam: float = 100.0
    eta: float = 100.0
    eta_min: float = 1.0
    eta_max: float = 1e3
    eta_factor: float = 2.0
    reject_worse: bool = True
    initial_rollouts: int = 5
    pid_noise: float = 0.1
    samples_per_iteration: int = 4
    explore_std: float = 0.05
    max_rollouts: int = 30
    warm_start_prior: bool = True
    fit_recent: int = 5
    policy_rollouts: int = 5
    cost: PouringCost = PouringCost()
    dynamics: DynamicsConfig = DynamicsConfig()
    ilqg: ILQGConfig = ILQGConfig()
    policy_fit: PolicyFitConfig = PolicyFitConfig()

    def __post_init__(self):
        check_ints(self, ("history", "inner_steps", "initial_rollouts", "max_rollouts", "fit_recent"))
        check_ints(self, ("samples_per_iteration", "policy_rollouts"), lo=0)
        check_numbers(self, ("lam", "pid_noise", "explore_std", "eta", "eta_min", "eta_max"), positive=False)
        check_numbers(self, ("eta_factor",))
        check_bools(self, ("reject_worse", "warm_start_prior"))
        check_instances(self, cost=PouringCost, dynamics=DynamicsConfig, ilqg=ILQGConfig,
                        policy_fit=PolicyFitConfig)
        if not self.eta_factor >= 1.0:
            raise ValueError(f"eta_factor={self.eta_factor!r}: must be >= 1")
        if not self.eta_min <= self.eta <= self.eta_max:
            raise ValueError(f"eta={self.eta!r}: must lie in [eta_min, eta_max] = "
                             f"[{self.eta_min}, {self.eta_max}]")
        v = self.policy_rollouts
        top = min(self.fit_recent, self.initial_rollouts + 1)
        if v > top:
            raise ValueError(f"policy_rollouts={v!r}: must be an integer in [0, {top}] "
                             f"(at most fit_recent and the initial rollouts + 1, so that every "
                             f"one is a real rollout from the first iteration on)")
        if self.max_rollouts < self.initial_rollouts + 1:
            raise ValueError(f"max_rollouts={self.max_rollouts!r}: must hold the initial data "
                             f"(initial_rollouts + 1 = {self.initial_rollouts + 1})")


@struct.dataclass
class GPSState:
    """Everything one seed's GPS run carries between iterations (N conditions, M = max_rollouts).

    X: [N, M, T+1, dx] augmented states and U: [N, M, T, du] controls of the rollouts
    kept; valid: [N, M] which slots hold one; count: rollouts written per condition
    (the next goes to slot count % M). nominal: the last evaluation rollouts
    (X [N, T+1, dx], U [N, T, du]), where iLQG starts. dynamics, trajectory,
    controller: the last fit and iLQG result, with a leading [N]. lam: [N] the
    policy term's weights and eta: [N] the trust-region weights (both traced, so a
    sweep over them is one program). params, opt_state: the policy and its optimizer.
    key; iteration.
    """

    X: jax.Array
    U: jax.Array
    valid: jax.Array
    count: jax.Array
    nominal: Trajectory
    dynamics: LinearGaussianDynamics
    prior: GMM
    trajectory: Trajectory
    controller: LinearGaussianController
    lam: jax.Array
    eta: jax.Array
    params: PolicyParams
    opt_state: Any
    key: jax.Array
    iteration: jax.Array


def history_policy(action, n: int, noise_std=0.0):
    """A rig policy from action(x: [4 n], t) -> u: [du] on the augmented state.

    The carry is the history [n, 4] of observations, padded at t = 0 with copies of
    s_0 (gpsjax.history); noise_std adds Gaussian exploration noise to u.
    """

    def policy(hist, s, t, key):
        hist = jnp.where(t == 0, history.init_history(s, n), history.push(hist, s))
        u = action(history.flatten(hist), t)
        return hist, u + noise_std * jax.random.normal(key, u.shape, u.dtype)

    return policy


def rig_policy(params: PolicyParams, n: int, noise_std=0.0):
    """The network policy as the rig runs it."""
    return history_policy(lambda x, t: policy_apply(params, x), n, noise_std)


def controller_rig_policy(ctrl: LinearGaussianController, n: int, noise_std=0.0):
    """One condition's linear-Gaussian controller (its mean) as the rig runs it."""
    return history_policy(lambda x, t: controller_mean(ctrl, x, t), n, noise_std)


def _insert(state_X, state_U, valid, count, X_new, U_new):
    """Write rollouts X_new: [N, S, T+1, dx], U_new: [N, S, T, du] into the ring buffer."""
    M = state_X.shape[1]
    S = X_new.shape[1]
    slots = (count[:, None] + jnp.arange(S)[None, :]) % M  # [N, S]
    rows = jnp.arange(state_X.shape[0])[:, None]
    return (state_X.at[rows, slots].set(X_new), state_U.at[rows, slots].set(U_new),
            valid.at[rows, slots].set(True), count + S)


def recent_mask(valid, count, recent: int):
    """valid: [N, M], count: [N] -> [N, M]: the slots of the `recent` newest rollouts."""
    M = valid.shape[1]
    age = (count[:, None] - 1 - jnp.arange(M)[None, :]) % M  # 0 = newest
    return valid & (age < recent)


def newest_rollouts(X, count, R: int):
    """X: [N, M, ...], count: [N] -> [N, R, ...]: each condition's R newest rollouts."""
    M = X.shape[1]
    slots = (count[:, None] - 1 - jnp.arange(R)[None, :]) % M  # [N, R]
    return X[jnp.arange(X.shape[0])[:, None], slots]


def controller_training_points(traj: Trajectory, ctrl: LinearGaussianController, X_visited,
                               max_velocity: float):
    """The policy's regression centres: the iLQG points and the visited states.

    traj: X [N, T+1, dx], U [N, T, du]; ctrl: K [N, T, du, dx], inv_cov [N, T, du, du];
    X_visited: [N, R, T, dx]. Returns (X_c [N (1+R), T, dx], U_c [N (1+R), T, du],
    K_c [N (1+R), T, du, dx], P_c [N (1+R), T, du, du]) with the labels
    U_c = u_hat + K (x - x_hat) clipped to +-max_velocity (the rig executes no more).
    """
    x_hat = traj.X[:, None, :-1]
    Xc = jnp.concatenate([x_hat, X_visited], axis=1)  # [N, 1+R, T, dx]
    Uc = traj.U[:, None] + jnp.einsum("ntux,nrtx->nrtu", ctrl.K, Xc - x_hat)
    Uc = jnp.clip(Uc, -max_velocity, max_velocity)
    R1 = Xc.shape[1]
    rep = lambda a: jnp.broadcast_to(a[:, None], (a.shape[0], R1) + a.shape[1:]).reshape(
        (-1,) + a.shape[1:])
    flat = lambda a: a.reshape((-1,) + a.shape[2:])
    return flat(Xc), flat(Uc), rep(ctrl.K), rep(ctrl.inv_cov)


def fit_policy_step(params: PolicyParams, opt_state, traj: Trajectory, ctrl: LinearGaussianController,
                    X_visited, key, config: PolicyFitConfig, max_velocity: float):
    """The inner loop's policy fit: regress pi onto the controllers at their training points.

    traj: X [N, T+1, dx], U [N, T, du]; ctrl: K [N, T, du, dx], inv_cov [N, T, du, du];
    X_visited: [N, R, T, dx] (the newest rollouts' states, see controller_training_points)
    or None for the paper's set (the iLQG points and samples around them only).
    -> (params, opt_state, metrics) as :func:`gpsjax.policy.fit_policy`.
    """
    if X_visited is None:
        return fit_policy_to_controllers(params, opt_state, traj, ctrl, key, config)
    Xc, Uc, Kc, Pc = controller_training_points(traj, ctrl, X_visited, max_velocity)
    return fit_policy(params, opt_state, Xc, Uc, Kc, key, config, Pc if config.use_precision else None)


def fit_local_dynamics(X, U, valid, count, key, config: "GPSConfig", prior: GMM | None = None):
    """Every condition's dynamics: NIW on the newest `fit_recent` rollouts, GMM prior on all kept.

    X: [N, M, T+1, dx], U: [N, M, T, du], valid: [N, M], count: [N]; prior: the mixtures
    of the last fit (leading [N]; or one mixture with config.dynamics.shared_prior) to
    warm-start EM from, None for k-means++. With a shared prior the one mixture is fitted
    over the recent rollouts of all conditions.
    Returns (dynamics: LinearGaussianDynamics with a leading [N], the mixtures, EM
    iterations run: [N] (or [] shared)).
    """
    dyn = config.dynamics
    recent = recent_mask(valid, count, config.fit_recent)
    if dyn.shared_prior:
        gmm, _, iters = fit_shared_prior(X, U, recent, key, dyn, prior)
        fit = lambda X, U, r: fit_dynamics_from_gmm(X, U, r, gmm, dyn)
        return jax.vmap(fit)(X, U, recent), gmm, iters

    def one(X, U, v, r, k, p):
        gmm, _, iters = fit_prior_gmm(X, U, v, k, dyn, p)
        return fit_dynamics_from_gmm(X, U, r, gmm, dyn), gmm, iters

    keys = jax.random.split(key, X.shape[0])
    if prior is None:
        return jax.vmap(lambda *a: one(*a, None))(X, U, valid, recent, keys)
    return jax.vmap(one)(X, U, valid, recent, keys, prior)


def make_gps_parts(config: GPSConfig, rollout_fn: Callable, fills, *, T: int, dt: float,
             max_velocity: float = 1.0, du: int = 1):
    """Build (init, iteration, evaluate) for the conditions fills: [N] (grams).

    init(key) -> GPSState; iteration(state) -> (state, metrics);
    evaluate(params, fills, key) -> rollouts of the noise-free policy on other fills.
    All pure and jittable; vmap them over keys / states for several seeds.
    """
    fills = jnp.asarray(fills, jnp.float64)
    N, n = fills.shape[0], config.history
    M = config.max_rollouts
    pour_cost = make_pouring_cost(config.cost, T)

    def cost(x, u, t):
        # the rig clips commands at +-max_velocity; without this the optimizer plans
        # with commands the wrist will not execute
        over = jax.nn.relu(jnp.abs(u) - max_velocity)
        return pour_cost(x, u, t) + jnp.where(t < T, 100.0 * jnp.sum(over**2), 0.0)

    def roll(policy_of, lanes, carry0, fills_, keys):
        """One rollout per (condition, lane), all in one vmapped program.

        fills_: [N]; lanes: a pytree with leading axis [L], lane l running the policy
        policy_of(lanes[l]) from carry0; keys: [N, L] -> X: [N, L, T+1, dx], U: [N, L, T, du],
        errors: [N, L]. One trace of the rig for every lane: the rig's step is most of
        the compiled program, so rollouts of several policies share one batch.
        """
        one = lambda lane, f, k: rollout_fn(policy_of(lane), carry0, f, k)
        r = jax.vmap(lambda f, ks: jax.vmap(lambda lane, k: one(lane, f, k))(lanes, ks))(fills_, keys)
        X = jax.vmap(jax.vmap(lambda S: history.augment(S, n)))(r.S)
        return X, r.U, r.error

    s0 = jnp.zeros((n, 4))
    S_noisy = config.samples_per_iteration

    def policy_rollouts(params, key, old_params=None):
        """The noise-free rollout + samples_per_iteration noisy ones of params on every
        condition -> X: [N, 1+S, T+1, dx], U: [N, 1+S, T, du], errors: [N] (noise-free).

        With old_params, also old_params' noise-free rollout under the same rig keys as
        params' (common random numbers, to compare the two), returned as a second
        (X [N, 1, T+1, dx], U, errors [N]); all 2 + S lanes in one batch.
        """
        k_eval, k_noisy = jax.random.split(key)
        ke = jax.random.split(k_eval, (N, 1))
        kn = jax.random.split(k_noisy, (N, S_noisy))
        pols, noise, keys = [params] * (1 + S_noisy), [0.0] + [config.explore_std] * S_noisy, [ke, kn]
        if old_params is not None:
            pols, noise, keys = pols + [old_params], noise + [0.0], keys + [ke]
        lanes = (jax.tree.map(lambda *a: jnp.stack(a), *pols), jnp.asarray(noise))
        X, U, err = roll(lambda lane: rig_policy(lane[0], n, lane[1]), lanes, s0, fills,
                         jnp.concatenate(keys, axis=1))
        new = (X[:, :1 + S_noisy], U[:, :1 + S_noisy], err[:, 0])
        if old_params is None:
            return new
        return new, (X[:, -1:], U[:, -1:], err[:, -1])

    def init(key, lam=None, eta=None) -> GPSState:
        """The initial state; lam and eta override config.lam and config.eta (may be traced).

        The policy starts as a clone of the PID rollouts (regression on their states
        and commands), so the policy term means something from the first step.
        """
        k_pid, k_eval, k_pol, k_dyn, k_clone, key = jax.random.split(key, 6)
        pid = PID(dt=dt, max_velocity=max_velocity)
        # the noise-free PID rollout first (the nominal trajectory), then the noisy ones
        R0 = config.initial_rollouts
        noise = jnp.asarray([0.0] + [config.pid_noise] * R0)
        keys = jnp.concatenate([jax.random.split(k_eval, (N, 1)), jax.random.split(k_pid, (N, R0))], 1)
        X, U, _ = roll(lambda sd: dataclasses.replace(pid, noise_std=sd), noise, pid.init(), fills, keys)
        dx = X.shape[-1]
        bX = jnp.zeros((N, M, T + 1, dx))
        bU = jnp.zeros((N, M, T, du))
        bX, bU, valid, count = _insert(bX, bU, jnp.zeros((N, M), bool), jnp.zeros((N,), jnp.int32), X, U)
        params = init_policy(k_pol, X[:, :, :-1], U)
        opt_state = init_opt_state(params, config.policy_fit)
        dx_ = X.shape[-1]
        params, opt_state, _ = regress_policy(params, opt_state, X[:, :, :-1].reshape(-1, dx_),
                                              U.reshape(-1, du), k_clone, config.policy_fit)
        nominal = Trajectory(X=X[:, 0], U=U[:, 0])
        dynamics, prior, _ = fit_local_dynamics(bX, bU, valid, count, k_dyn, config)
        zeros_ctrl = LinearGaussianController(
            K=jnp.zeros((N, T, du, dx)), k=U[:, 0], cov=jnp.tile(jnp.eye(du), (N, T, 1, 1)),
            chol_cov=jnp.tile(jnp.eye(du), (N, T, 1, 1)), inv_cov=jnp.tile(jnp.eye(du), (N, T, 1, 1)))
        return GPSState(X=bX, U=bU, valid=valid, count=count, nominal=nominal, dynamics=dynamics,
                        prior=prior, trajectory=nominal, controller=zeros_ctrl,
                        lam=jnp.full((N,), config.lam if lam is None else lam, jnp.float64),
                        eta=jnp.full((N,), config.eta if eta is None else eta, jnp.float64),
                        params=params,
                        opt_state=opt_state, key=key,
                        iteration=jnp.zeros((), jnp.int32))

    def inner_loop(state: GPSState, dynamics, key):
        """inner_steps x (iLQG step on every condition, one policy fit)."""
        R = config.policy_rollouts
        X_visited = newest_rollouts(state.X, state.count, R)[:, :, :-1] if R else None

        pi_old = lambda x, t: policy_apply(state.params, x)

        def inner(carry, inp):
            traj, params, opt_state = carry
            j, k = inp
            pi = lambda x, t: policy_apply(params, x)

            def step(d, tr, lam, eta):
                anchored = policy_deviation_cost(cost, pi_old, eta, T)
                return ilqg_step(d, anchored, tr, pi, lam, config.ilqg)

            traj, ctrl, info = jax.vmap(step)(dynamics, traj, state.lam, state.eta)
            params, opt_state, fit = fit_policy_step(params, opt_state, traj, ctrl, X_visited, k,
                                                     config.policy_fit, max_velocity)
            return (traj, params, opt_state), (ctrl, info, fit)

        (traj, params, opt_state), (ctrls, infos, fits) = jax.lax.scan(
            inner, (state.nominal, state.params, state.opt_state),
            (jnp.arange(config.inner_steps), jax.random.split(key, config.inner_steps)))
        ctrl = jax.tree.map(lambda a: a[-1], ctrls)
        return traj, ctrl, params, opt_state, infos, fits

    def fit(state: GPSState, key):
        """-> (dynamics, prior mixtures, EM iterations): see fit_local_dynamics."""
        warm = state.prior if config.warm_start_prior else None
        return fit_local_dynamics(state.X, state.U, state.valid, state.count, key, config, warm)

    def iteration(state: GPSState):
        k_dyn, k_fit, k_roll, key = jax.random.split(state.key, 4)
        dynamics, prior, em_iterations = fit(state, k_dyn)
        traj, ctrl, params, opt_state, infos, fits = inner_loop(state, dynamics, k_fit)
        params_fit = params

        (Xn, Un, errors), (Xo, Uo, err_o) = policy_rollouts(params, k_roll, state.params)
        rollout_cost = jax.vmap(jax.vmap(lambda X, U: total_cost(cost, X, U)))
        new_cost, old_cost = rollout_cost(Xn[:, :1], Un[:, :1])[:, 0], rollout_cost(Xo, Uo)[:, 0]
        accept = (jnp.sum(new_cost) <= jnp.sum(old_cost)) | (not config.reject_worse)
        # a rejected step failed as a whole: every condition's next step is smaller
        better = (new_cost < old_cost) & accept
        eta = jnp.clip(jnp.where(better, state.eta / config.eta_factor, state.eta * config.eta_factor),
                       config.eta_min, config.eta_max)
        pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(accept, x, y), a, b)
        params, opt_state = pick((params, opt_state), (state.params, state.opt_state))
        nominal = pick(Trajectory(X=Xn[:, 0], U=Un[:, 0]), Trajectory(X=Xo[:, 0], U=Uo[:, 0]))
        errors = jnp.where(accept, errors, err_o)
        held_cost = jnp.where(accept, new_cost, old_cost)
        # newest last: the new policy's rollouts are what fit_recent sees first
        bX, bU, valid, count = _insert(state.X, state.U, state.valid, state.count,
                                       jnp.concatenate([Xo, Xn], 1), jnp.concatenate([Uo, Un], 1))
        new = state.replace(X=bX, U=bU, valid=valid, count=count,
                            nominal=nominal, dynamics=dynamics, prior=prior,
                            trajectory=traj, controller=ctrl, eta=eta,
                            params=params, opt_state=opt_state,
                            key=key, iteration=state.iteration + 1)
        metrics = {
            "errors_g": errors,  # [N] true grams poured - target, noise-free rollouts of the held policy
            "cost": jnp.mean(held_cost),  # the pouring cost of those rollouts
            "cost_old": jnp.mean(old_cost),  # the old policy's, same rig keys
            "accepted": accept,  # [] whether the new policy replaced the old one
            "ilqg_cost_before": infos["cost_before"][0],  # [N], under the model, first inner step
            "ilqg_cost_after": infos["cost_after"][-1],  # [N], last inner step
            "ilqg_status": jnp.max(infos["status"], axis=0),  # [N] worst status over inner steps
            "policy_loss": fits["final_loss"][-1],
            "eta": eta,  # [N] trust-region weights for the next iteration
            "em_iterations": em_iterations,  # [N] EM iterations of the prior fits ([] if shared)
        }
        metrics.update(health.iteration_health(  # statuses and the non-finite quantities
            state=state, dynamics=dynamics, trajectory=traj, controller=ctrl, params=params_fit,
            fits=fits, costs=(new_cost, old_cost), errors=errors))
        return new, metrics

    def evaluate(params, eval_fills, key):
        """Noise-free policy rollouts on eval_fills: [E] -> errors: [E] (g)."""
        eval_fills = jnp.asarray(eval_fills, jnp.float64)
        _, _, err = roll(lambda sd: rig_policy(params, n, sd), jnp.zeros(1), s0, eval_fills,
                         jax.random.split(key, (eval_fills.shape[0], 1)))
        return err[:, 0]

    return GPSFunctions(init, iteration, evaluate, fit, inner_loop, policy_rollouts)


class GPSFunctions(NamedTuple):
    """What make_gps_parts builds. The last three are the iteration's parts, apart for
    benchmarks and notebooks: fit(state, key) -> dynamics; inner_loop(state, dynamics, key)
    -> (trajectory, controller, params, opt_state, infos, fits); policy_rollouts(params, key,
    old_params=None) -> (X: [N, 1+S, T+1, dx], U, errors: [N]) (and the old policy's
    noise-free rollouts under the same keys, when old_params is given)."""

    init: Callable
    iteration: Callable
    evaluate: Callable
    fit: Callable
    inner_loop: Callable
    policy_rollouts: Callable


def make_gps(config: GPSConfig, rollout_fn: Callable, fills, **kw):
    """(init, iteration, evaluate): see make_gps_parts."""
    return make_gps_parts(config, rollout_fn, fills, **kw)[:3]
