"""collect: the rollouts of one iteration, all conditions and lanes in one vmapped batch.

On a simulator (``problem.rollout``) every rollout of an iteration is one batch of
lanes per condition; on a robot the same dict comes from ``gpsjax.gps.host``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gpsjax import history
from gpsjax.gps.config import GPSConfig
from gpsjax.gps.problem import Problem, open_loop_policy, policy_carry, rig_policy, rollout_cost


def roll(problem: Problem, n: int, policy_of, lanes, carry0, conditions, keys, per_condition: bool = False):
    """One rollout per (condition, lane), all in one vmapped program.

    conditions: [N]; lanes: a pytree with leading axis [L] (per_condition: [N, L]), lane l
    running the policy policy_of(lanes[l]) from carry0; keys: [N, L] -> X: [N, L, T+1, dx]
    (augmented with history n), U: [N, L, T, du], errors: [N, L]. One trace of the rig for
    every lane: the rig's step is most of the compiled program, so rollouts of several
    policies share one batch.
    """
    N, L = keys.shape[:2]
    # one vmap over the N * L (condition, lane) pairs, not a vmap of a vmap: under vmap every
    # lax.scan of the rig batches its body once per vmap level (and its nested loops inside
    # each), so each level of vmap is a whole re-trace of the rig's loops
    flat = lambda a: a.reshape((N * L,) + a.shape[2:])
    lanes = jax.tree.map(lambda a: flat(a if per_condition else jnp.broadcast_to(a, (N,) + a.shape)), lanes)
    fills = flat(jnp.broadcast_to(jnp.asarray(conditions)[:, None], (N, L)))
    r = jax.vmap(lambda lane, f, k: problem.rollout(policy_of(lane), carry0, f, k))(lanes, fills, flat(keys))
    unflat = lambda a: a.reshape((N, L) + a.shape[1:])
    X = unflat(jax.vmap(lambda S: history.augment(S, n))(r.S))
    return X, unflat(r.U), unflat(r.error)


def eval_keys(problem: Problem, config: GPSConfig, eval_key):
    """The rig keys of the D eval draws: [N, D] (the same for every iteration)."""
    return jax.random.split(eval_key, (problem.num_conditions, config.eval_draws))


def collect_lanes(problem: Problem, config: GPSConfig, params, key, old_params=None, eval_key=None):
    """The lanes of an iteration's rollouts -> ((params [L, ...], noise [L]), keys [N, L]):
    params' noise-free rollout and samples_per_iteration noisy ones (fresh rig keys); with
    old_params, old_params' noise-free rollout under the first one's rig keys (common
    random numbers), and with config.sample_held its samples_per_iteration noisy ones under
    the noisy ones' keys; with eval_key, params' noise-free rollouts on the D eval draws."""
    N, S, D = problem.num_conditions, config.samples_per_iteration, config.eval_draws
    k_eval, k_noisy = jax.random.split(key)
    ke = jax.random.split(k_eval, (N, 1))
    kn = jax.random.split(k_noisy, (N, S))
    pols, noise, keys = [params] * (1 + S), [0.0] + [config.explore_std] * S, [ke, kn]
    if old_params is not None:
        pols, noise, keys = pols + [old_params], noise + [0.0], keys + [ke]
        if config.sample_held:  # the held policy's noisy samples, on the candidate's keys
            pols, noise, keys = pols + [old_params] * S, noise + [config.explore_std] * S, keys + [kn]
    if eval_key is not None:
        pols, noise, keys = pols + [params] * D, noise + [0.0] * D, keys + [eval_keys(problem, config, eval_key)]
    lanes = (jax.tree.map(lambda *a: jnp.stack(a), *pols), jnp.asarray(noise))
    return lanes, jnp.concatenate(keys, axis=1)


def open_loop_lanes(config: GPSConfig, old: bool) -> tuple[list, list]:
    """collect_lanes' noisy lanes that play open loop (the first open_loop_samples of each
    policy's) and the noise-free lane of the same policy each follows: ([their indices],
    [their sources'])."""
    S, k = config.samples_per_iteration, config.open_loop_samples
    noisy, source = list(range(1, 1 + k)), [0] * k
    if old and config.sample_held:
        noisy, source = noisy + list(range(2 + S, 2 + S + k)), source + [1 + S] * k
    return noisy, source


def roll_open_loop_samples(problem: Problem, config: GPSConfig, policy_of, lanes, carry0, keys, old: bool):
    """roll of collect_lanes' lanes under open_loop_samples: first every lane but the open-loop
    ones, then each of those playing its policy's noise-free commands (open_loop_lanes) with its
    noise and key -> X, U, errors as roll's, in the lanes' order."""
    n, rho, L = config.history, config.explore_corr, keys.shape[1]
    noisy, source = open_loop_lanes(config, old)
    first = [i for i in range(L) if i not in noisy]
    take = lambda tree, idx: jax.tree.map(lambda a: a[jnp.asarray(idx)], tree)
    X1, U1, e1 = roll(problem, n, policy_of, take(lanes, first), carry0, problem.conditions, keys[:, first])
    U_src = U1[:, jnp.asarray([first.index(j) for j in source])]  # [N, Ln, T, du]
    replay = lambda lane: open_loop_policy(lane[0], n, lane[1], rho)
    X2, U2, e2 = roll(problem, n, replay, (U_src, jnp.broadcast_to(lanes[1][jnp.asarray(noisy)], U_src.shape[:2])),
                      carry0, problem.conditions, keys[:, noisy], per_condition=True)
    order = jnp.argsort(jnp.asarray(first + noisy))
    return tuple(jnp.concatenate([a, b], axis=1)[:, order] for a, b in ((X1, X2), (U1, U2), (e1, e2)))


def split_lanes(problem: Problem, config: GPSConfig, X, U, err, old: bool, evaluated: bool) -> dict:
    """The rollouts of collect_lanes' lanes (X: [N, L, T+1, dx], U, err: [N, L]) as collect's dict."""
    S = config.samples_per_iteration
    out = {"X": X[:, :1 + S], "U": U[:, :1 + S], "errors": err[:, 0], "old": None,
           "eval_errors": None, "eval_cost": None}
    i = 1 + S
    if old:
        w = 1 + S if config.sample_held else 1
        out["old"] = (X[:, i:i + w], U[:, i:i + w], err[:, i])
        i += w
    if evaluated:
        out["eval_errors"] = err[:, i:]
        out["eval_cost"] = rollout_cost(problem, X[:, i:], U[:, i:])
    return out


def collect(problem: Problem, config: GPSConfig, params, key, old_params=None, eval_key=None) -> dict:
    """Every rollout of an iteration in one batch of lanes (see collect_lanes), on
    problem.rollout.
    -> dict: X [N, 1+S, T+1, dx], U [N, 1+S, T, du], errors [N] (the noise-free one);
    old: (X [N, 1 (+S with sample_held), T+1, dx], U, errors [N] (the noise-free one)) or
    None; eval_errors [N, D], eval_cost [N, D] (the cost of each eval rollout) or None.
    """
    n, rho = config.history, config.explore_corr
    lanes, keys = collect_lanes(problem, config, params, key, old_params, eval_key)
    s0 = policy_carry(n, problem.obs_dim, problem.du, rho)
    apply = problem.policy.apply
    policy_of = lambda lane: rig_policy(lane[0], n, lane[1], apply, rho)
    if config.open_loop_samples:
        X, U, err = roll_open_loop_samples(problem, config, policy_of, lanes, s0, keys, old_params is not None)
    else:
        X, U, err = roll(problem, n, policy_of, lanes, s0, problem.conditions, keys)
    return split_lanes(problem, config, X, U, err, old_params is not None, eval_key is not None)


def evaluate(problem: Problem, config: GPSConfig, params, conditions, key):
    """Noise-free policy rollouts on other conditions: [E] -> errors: [E]."""
    n = config.history
    conditions = jnp.asarray(conditions, jnp.float64)
    s0 = jnp.zeros((n, problem.obs_dim))
    apply = problem.policy.apply
    _, _, err = roll(problem, n, lambda sd: rig_policy(params, n, sd, apply), jnp.zeros(1), s0,
                     conditions, jax.random.split(key, (conditions.shape[0], 1)))
    return err[:, 0]
