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
                           init_opt_state, init_policy, policy_apply, policy_linearize, regress_policy)


STEP_RULES = ("kl", "legacy")
# What a run's config means where it lacks these fields: it was made before they existed,
# when the algorithm ran without them (read by scripts that rebuild a GPSConfig from JSON).
ABSENT_FIELDS = {"sample_held": False, "exact_history": False}
_ETA_BISECTION_STEPS = 10  # halves log eta's bracket (of [1e-2, 1e6] by default) to 2 %


@dataclasses.dataclass(frozen=True)
class GPSConfig:
    """The algorithm's settings (the task and the rig are configured apart).

    step_rule: how far each iteration moves and what it keeps.
        "legacy" (default): eta_c x / eta_factor after each accepted iteration by
        whether condition c's cost fell, the paper's lam term and inner loop, the whole
        iteration rejected when its summed cost rose (reject_worse; see eta below).
        "kl" (experimental, RESULTS.md; MDGPS, Montgomery & Levine 2016, with the step adjustment of
        Levine & Abbeel 2014 as in cbfinn/gps): on every condition c the iLQG step is
        the one whose trajectory stays within a KL bound eps_c of the policy that
        collected the data, KL = mean_t ||u_t - pi_lin(x_t)||^2 / (2 explore_std^2)
        along the model's predicted trajectory (the KL of two policies with the shared
        covariance explore_std^2; pi_lin: pi_old linearized around the step's expansion
        point, as the eta term's Gauss-Newton cost sees it, so that the KL goes to 0 as
        eta grows whatever the forecast does), the weight eta_c of eta_c ||u - pi_old(x)||^2
        found by bisection in log eta over [eta_min, eta_max]. eps_c = kl_step *
        step_mult_c, and step_mult_c moves by predicted / (2 (predicted - actual))
        (clipped to [0.1, 5]) within [step_mult_min, step_mult_max], where predicted
        is the model's improvement of the task cost along the trajectory and actual
        the measured one: the mean cost over the eval_draws fixed scale-delay draws
        of the new policy against the old one's on the same draws. A step whose model
        was right grows the next; one that was not shrinks it. Meant with inner_steps
        1, lam 0, reject_worse off, eta_min 1e-2, eta_max 1e6 (MDGPS's C- and S-step).
    kl_step: the base bound, per timestep (2: an RMS change of 2 explore_std).
    eval_draws: D, the fixed scale-delay draws on which every iteration evaluates the
        new policy on every condition (reported: the held policy's errors there) (the same keys for the whole run, so that
        iteration compares with iteration); also what "actual" improvement means.
    compare_on_eval: legacy rule: compare new and old policy (reject_worse, the eta
        rule) by their mean cost over the eval draws instead of one common draw.
    inner_steps: iLQG step + policy fit pairs per iteration (the paper: 10; MDGPS: 1).
    lam: the weight of the paper's policy term lam ||u - pi(x)||^2 (rad/s)^-2, which
        pulls every iLQG step toward the policy as the inner loop refits it (0 with the
        KL rule: the bound to pi_old is the step's only tie).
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
        conditions (same rig keys; with the KL rule, the eval draws) is higher; the step is retried next iteration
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
    sample_held: the legacy rule with its common-draw comparison (no effect with the KL rule
        or compare_on_eval, which add the candidate's rollouts only) draws
        samples_per_iteration noisy rollouts of the held policy too, beside its noise-free
        one and on the candidate's rig keys, and adds to the data only the 1 +
        samples_per_iteration rollouts of the policy it keeps. The next dynamics fit
        (fit_recent newest) then lies around the next iteration's pi_old and nominal.
        Without it (the paper's) a rejected candidate's rollouts are what the next fit
        sees, while iLQG linearizes around the held policy, up to 1 rad of wrist angle
        away: the model's one-step error on new rollouts was 8x its own sd (RESULTS.md;
        on by default since its 10-seed study: the same final error, reached in half the
        iterations; on a long-delay rig 7.5 against 13 g after 30).
    exact_history: the dynamics fit models only the newest observation's transition,
        s_{t+1} | [x_t, u_t]; the older copies in x_{t+1} are x_t's shifted, exactly
        (gpsjax.dynamics.niw.expand_history), with no noise. Fitted freely (False, the
        paper's), those 3/4 of the rows are only near the shift after 5 rollouts and their
        errors compound in iLQG's forecasts; the mixture is over 21 dimensions, not 33.
    """

    history: int = 4
    step_rule: str = "legacy"
    kl_step: float = 2.0
    step_mult_min: float = 0.1
    step_mult_max: float = 10.0
    eval_draws: int = 8
    compare_on_eval: bool = False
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
    sample_held: bool = True
    exact_history: bool = True
    policy_rollouts: int = 5
    cost: PouringCost = PouringCost()
    dynamics: DynamicsConfig = DynamicsConfig()
    ilqg: ILQGConfig = ILQGConfig()
    policy_fit: PolicyFitConfig = PolicyFitConfig()

    def __post_init__(self):
        if self.step_rule not in STEP_RULES:
            raise ValueError(f"step_rule={self.step_rule!r}: must be one of {STEP_RULES}")
        check_ints(self, ("history", "inner_steps", "initial_rollouts", "max_rollouts", "fit_recent",
                          "eval_draws"))
        check_numbers(self, ("kl_step", "step_mult_min", "step_mult_max"))
        if not self.step_mult_min <= 1.0 <= self.step_mult_max:
            raise ValueError(f"step_mult_min={self.step_mult_min!r}, step_mult_max={self.step_mult_max!r}: "
                             f"must bracket 1 (the first step is kl_step)")
        check_ints(self, ("samples_per_iteration", "policy_rollouts"), lo=0)
        check_numbers(self, ("lam", "pid_noise", "explore_std", "eta", "eta_min", "eta_max"), positive=False)
        check_numbers(self, ("eta_factor",))
        check_bools(self, ("reject_worse", "warm_start_prior", "compare_on_eval", "sample_held",
                                 "exact_history"))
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
    sweep over them is one program); step_mult: [N] the KL rule's step multipliers;
    held_cost: [N] the held policy's mean cost over the eval draws (0 before the first
    iteration) and held_eval_errors: [N, D] its errors there (NaN until an iteration keeps
    a policy: the initial one is not evaluated); eval_key: the key of the run's fixed eval
    draws. params, opt_state: the policy and its optimizer.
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
    step_mult: jax.Array
    held_cost: jax.Array
    held_eval_errors: jax.Array
    eval_key: jax.Array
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


def adjust_step(step_mult, predicted, actual, lo: float, hi: float):
    """The step multiplier after an iteration (Levine & Abbeel 2014; cbfinn/gps's MDGPS):
    x predicted / (2 (predicted - actual)), that factor clipped to [0.1, 5], the result to
    [lo, hi]. For a quadratic model that is exact the factor is 1/2 only where the step
    overshot its optimum (actual = 0 at twice the best step); a step that did as the model
    said (actual = predicted) grows by 5, one that made things worse (actual < 0) shrinks.
    All [N] (or scalars)."""
    mult = predicted / (2.0 * jnp.maximum(predicted - actual, 1e-4))
    return jnp.clip(step_mult * jnp.clip(mult, 0.1, 5.0), lo, hi)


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

    D = config.eval_draws

    def collect(params, key, old_params=None, eval_key=None, old_samples=False):
        """Every rollout of an iteration in one batch of lanes, per condition: params'
        noise-free rollout and samples_per_iteration noisy ones (fresh rig keys); with
        old_params, old_params' noise-free rollout under the first one's rig keys (common
        random numbers); with eval_key, params' noise-free rollouts on the D eval draws.
        -> dict: X [N, 1+S, T+1, dx], U [N, 1+S, T, du], errors [N] (the noise-free one);
        old: (X [N, 1, T+1, dx], U, errors [N]) or None; eval_errors [N, D], eval_cost
        [N, D] (the pouring cost of each eval rollout) or None.
        """
        k_eval, k_noisy = jax.random.split(key)
        ke = jax.random.split(k_eval, (N, 1))
        kn = jax.random.split(k_noisy, (N, S_noisy))
        pols, noise, keys = [params] * (1 + S_noisy), [0.0] + [config.explore_std] * S_noisy, [ke, kn]
        if old_params is not None:
            pols, noise, keys = pols + [old_params], noise + [0.0], keys + [ke]
            if old_samples:  # the held policy's noisy samples on the candidate's keys
                pols, noise, keys = pols + [old_params] * S_noisy, noise + [config.explore_std] * S_noisy, keys + [kn]
        if eval_key is not None:
            pols, noise, keys = pols + [params] * D, noise + [0.0] * D, keys + [eval_keys(eval_key)]
        lanes = (jax.tree.map(lambda *a: jnp.stack(a), *pols), jnp.asarray(noise))
        X, U, err = roll(lambda lane: rig_policy(lane[0], n, lane[1]), lanes, s0, fills,
                         jnp.concatenate(keys, axis=1))
        out = {"X": X[:, :1 + S_noisy], "U": U[:, :1 + S_noisy], "errors": err[:, 0], "old": None,
               "eval_errors": None, "eval_cost": None}
        i = 1 + S_noisy
        if old_params is not None:
            w = 1 + S_noisy if old_samples else 1
            out["old"] = (X[:, i:i + w], U[:, i:i + w], err[:, i])
            i += w
        if eval_key is not None:
            out["eval_errors"] = err[:, i:]
            out["eval_cost"] = rollout_cost(X[:, i:], U[:, i:])
        return out

    def eval_keys(eval_key):
        """The rig keys of the D eval draws: [N, D] (the same for every iteration)."""
        return jax.random.split(eval_key, (N, D))

    def policy_rollouts(params, key, old_params=None):
        """The noise-free rollout + samples_per_iteration noisy ones of params on every
        condition -> X: [N, 1+S, T+1, dx], U: [N, 1+S, T, du], errors: [N] (noise-free).

        With old_params, also old_params' noise-free rollout under the same rig keys as
        params' (common random numbers, to compare the two), returned as a second
        (X [N, 1, T+1, dx], U, errors [N]); all 2 + S lanes in one batch.
        """
        r = collect(params, key, old_params)
        new = (r["X"], r["U"], r["errors"])
        return new if old_params is None else (new, r["old"])

    rollout_cost = jax.vmap(jax.vmap(lambda X, U: total_cost(cost, X, U)))  # [N, L, ...] -> [N, L]

    def init(key, lam=None, eta=None) -> GPSState:
        """The initial state; lam and eta override config.lam and config.eta (may be traced).

        The policy starts as a clone of the PID rollouts (regression on their states
        and commands), so the policy term means something from the first step.
        """
        k_pid, k_eval, k_pol, k_dyn, k_clone, key = jax.random.split(key, 6)
        # the eval draws' key, folded out of the run's key so that the other streams stay as
        # they were before the eval draws existed
        eval_key = jax.random.fold_in(key, 0x5EED)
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
                        step_mult=jnp.ones((N,), jnp.float64), held_cost=jnp.zeros((N,), jnp.float64),
                        # not measured until a policy is kept (NaN: never counted as within)
                        held_eval_errors=jnp.full((N, config.eval_draws), jnp.nan, jnp.float64),
                        eval_key=eval_key, params=params,
                        opt_state=opt_state, key=key,
                        iteration=jnp.zeros((), jnp.int32))

    def inner_loop(state: GPSState, dynamics, key):
        """inner_steps x (iLQG step on every condition, one policy fit)."""
        R = config.policy_rollouts
        X_visited = newest_rollouts(state.X, state.count, R)[:, :, :-1] if R else None

        pi_old = lambda x, t: policy_apply(state.params, x)

        def kl_to(ref):
            """The KL to pi_old linearized around ref (the step's expansion point, Gauss-Newton
            as the eta term's cost): tr -> mean_t ||u_t - pi_lin(x_t)||^2 / (2 explore_std^2),
            pi_lin(x) = pi_old(x_hat) + J (x - x_hat). It is what the eta term bounds: as eta
            grows iLQG's step goes to pi_lin and this to 0, whatever the model's forecast does
            (with the network itself, a forecast that leaves x_hat keeps it large)."""
            u_hat, J = jax.vmap(lambda x: policy_linearize(state.params, x))(ref.X[:-1])

            def kl(tr):
                lin = u_hat + jnp.einsum("tux,tx->tu", J, tr.X[:-1] - ref.X[:-1])
                return jnp.mean(jnp.sum((tr.U - lin) ** 2, -1)) / (2.0 * config.explore_std**2)

            return kl

        def inner(carry, inp):
            traj, params, opt_state = carry
            j, k = inp
            pi = lambda x, t: policy_apply(params, x)

            def step(d, tr, lam, eta):
                anchored = policy_deviation_cost(cost, pi_old, eta, T)
                return ilqg_step(d, anchored, tr, pi, lam, config.ilqg)

            def bounded_step(d, tr, lam, bound):
                """The iLQG step with the smallest eta in [eta_min, eta_max] whose
                trajectory's KL to pi_old is within bound (bisection in log eta; KL falls
                as eta grows); eta_max when none is."""
                kl = kl_to(tr)
                kl_at = lambda log_eta: kl(step(d, tr, lam, jnp.exp(log_eta))[0])

                def bisect(_, lo_hi):
                    lo, hi = lo_hi
                    mid = 0.5 * (lo + hi)
                    over = kl_at(mid) > bound
                    return jnp.where(over, mid, lo), jnp.where(over, hi, mid)

                lo, hi = jnp.log(config.eta_min), jnp.log(config.eta_max)
                _, hi = jax.lax.fori_loop(0, _ETA_BISECTION_STEPS, bisect, (lo, hi))
                eta = jnp.where(kl_at(lo) <= bound, config.eta_min, jnp.exp(hi))
                # the model's own forecast of staying with pi_old (the step at eta_max):
                # the predicted improvement compares two forecasts of one model
                stay = step(d, tr, lam, config.eta_max)[0]
                tr, ctrl, info = step(d, tr, lam, eta)
                return tr, ctrl, {**info, "eta": eta, "kl": kl(tr), "model_cost_old": total_cost(cost, stay.X, stay.U)}

            def eta_step(d, tr, lam, eta):
                old = total_cost(cost, tr.X, tr.U)  # the nominal's (the old policy's rollout)
                kl = kl_to(tr)
                tr, ctrl, info = step(d, tr, lam, eta)
                return tr, ctrl, {**info, "eta": eta, "kl": kl(tr), "model_cost_old": old}

            if config.step_rule == "kl":
                bound = config.kl_step * state.step_mult
                traj, ctrl, info = jax.vmap(bounded_step)(dynamics, traj, state.lam, bound)
            else:
                traj, ctrl, info = jax.vmap(eta_step)(dynamics, traj, state.lam, state.eta)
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
        # kl: the model's forecast for pi_old against its forecast for the step; legacy:
        # the nominal rollout's cost against the forecast
        predicted_improvement = infos["model_cost_old"][0] - rollout_cost(traj.X[:, None], traj.U[:, None])[:, 0]

        legacy = config.step_rule == "legacy"
        single = legacy and not config.compare_on_eval  # old and new on one common draw
        r = collect(params, k_roll, state.params if single else None, state.eval_key,
                    old_samples=single and config.sample_held)
        Xn, Un, errors = r["X"], r["U"], r["errors"]
        new_cost = rollout_cost(Xn[:, :1], Un[:, :1])[:, 0]
        eval_cost = jnp.mean(r["eval_cost"], axis=1)  # [N] over the D fixed draws
        first = state.iteration == 0  # the held policy has no eval cost yet
        held = jnp.where(first, eval_cost, state.held_cost)  # [N] on the eval draws
        actual = held - eval_cost  # [N] measured improvement (0 in the first: not measured)
        if legacy:
            if single:
                Xo, Uo, err_o = r["old"]
                cmp_new, old_cost = new_cost, rollout_cost(Xo[:, :1], Uo[:, :1])[:, 0]
            else:
                cmp_new, old_cost = eval_cost, held
            accept = (jnp.sum(cmp_new) <= jnp.sum(old_cost)) | (not config.reject_worse)
            # a rejected step failed as a whole: every condition's next step is smaller
            better = (cmp_new < old_cost) & accept
            eta = jnp.clip(jnp.where(better, state.eta / config.eta_factor, state.eta * config.eta_factor),
                           config.eta_min, config.eta_max)
            step_mult = state.step_mult
        else:
            old_cost = held
            accept = (jnp.sum(eval_cost) <= jnp.sum(old_cost)) | (not config.reject_worse)
            eta = infos["eta"][-1]
            step_mult = jnp.where(first, state.step_mult,
                                  adjust_step(state.step_mult, predicted_improvement, actual,
                                              config.step_mult_min, config.step_mult_max))
        pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(accept, x, y), a, b)
        params, opt_state = pick((params, opt_state), (state.params, state.opt_state))
        if single:
            nominal = pick(Trajectory(X=Xn[:, 0], U=Un[:, 0]), Trajectory(X=Xo[:, 0], U=Uo[:, 0]))
            errors = jnp.where(accept, errors, err_o)
            if config.sample_held:  # only the kept policy's rollouts: the next fit is around it
                X_in, U_in = pick(Xn, Xo), pick(Un, Uo)
            else:
                X_in, U_in = jnp.concatenate([Xo, Xn], 1), jnp.concatenate([Uo, Un], 1)
        else:  # a rejected step keeps the old nominal; the new rollouts are data either way
            nominal = pick(Trajectory(X=Xn[:, 0], U=Un[:, 0]), state.nominal)
            X_in, U_in = Xn, Un
        held_cost = jnp.where(accept, eval_cost, state.held_cost)  # on the eval draws
        held_eval_errors = jnp.where(accept, r["eval_errors"], state.held_eval_errors)
        # newest last: the new policy's rollouts are what fit_recent sees first
        bX, bU, valid, count = _insert(state.X, state.U, state.valid, state.count, X_in, U_in)
        new = state.replace(X=bX, U=bU, valid=valid, count=count,
                            nominal=nominal, dynamics=dynamics, prior=prior,
                            trajectory=traj, controller=ctrl, eta=eta, step_mult=step_mult,
                            held_cost=held_cost, held_eval_errors=held_eval_errors,
                            params=params, opt_state=opt_state,
                            key=key, iteration=state.iteration + 1)
        metrics = {
            "errors_g": errors,  # [N] true grams poured - target, one noise-free rollout (fresh draw)
            "eval_errors_g": held_eval_errors,  # [N, D] the held policy on the run's fixed eval draws
            "candidate_eval_errors_g": r["eval_errors"],  # [N, D] the new policy's, kept or not
            "cost": jnp.mean(jnp.where(accept, new_cost, old_cost) if single else new_cost),  # errors_g's
            "cost_old": jnp.mean(old_cost),  # the old policy's: same rig keys, or on the eval draws
            "eval_cost": eval_cost,  # [N] the new policy's mean cost over the eval draws
            "accepted": accept,  # [] whether the new policy replaced the old one
            "predicted_improvement": predicted_improvement,  # [N] of the task cost, under the model
            "actual_improvement": actual,  # [N] on the eval draws (0 in the first: not measured)
            "step_mult": step_mult,  # [N] the KL rule's multipliers for the next iteration
            "kl": infos["kl"][-1],  # [N] the last step's KL to pi_old along its trajectory
            "ilqg_cost_before": infos["cost_before"][0],  # [N], under the model, first inner step
            "ilqg_cost_after": infos["cost_after"][-1],  # [N], last inner step
            "ilqg_status": jnp.max(infos["status"], axis=0),  # [N] worst status over inner steps
            "policy_loss": fits["final_loss"][-1],
            "eta": eta,  # [N] trust-region weights (kl: solved this iteration; legacy: for the next)
            "em_iterations": em_iterations,  # [N] EM iterations of the prior fits ([] if shared)
        }
        metrics.update(health.iteration_health(  # statuses and the non-finite quantities
            state=state, dynamics=dynamics, trajectory=traj, controller=ctrl, params=params_fit,
            fits=fits, costs=(new_cost, old_cost, eval_cost), errors=(errors, r["eval_errors"])))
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
