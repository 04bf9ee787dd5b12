"""The sample-based step: a PI2 update of the held policy's commands from its own rollouts.

Where the local linear model is wrong about the rig (the wide cup's hover at the lip:
RESULTS.md), every model-based candidate can be worse than the held policy, iteration
after iteration. The held policy's own noisy rollouts still say which exploration helped.
PI2 (Theodorou, Buchli & Schaal 2010) weighs each rollout i at each t by its cost-to-go,
w_it = exp(-h (S_it - min_j S_jt) / (max_j S_jt - min_j S_jt)) normalized over i, and moves
the command at t by the weighted mean of the exploration noise, du_t = sum_i w_it eps_it;
as in PI-GPS (Chebotar et al. 2017) the policy is then regressed onto its own commands plus
that change at the rollouts' states. No model enters: the step is as good as the samples.

Pure functions of one condition's rollouts, batched over the conditions at the edge.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gpsjax.control.cost import stage_costs
from gpsjax.gps.config import GPSConfig
from gpsjax.gps.problem import Problem
from gpsjax.gps.state import GPSState, has_eval_cost, recent_mask
from gpsjax.policy import regress_policy


def cost_to_go(c):
    """c: [..., T+1] stage costs (the last one terminal) -> [..., T]: S_t = sum_{tau >= t} c_tau."""
    return jnp.flip(jnp.cumsum(jnp.flip(c, -1), -1), -1)[..., :-1]


def pi2_weights(S, mask, h: float):
    """PI2's weights over rollouts, per t. S: [R, T] costs-to-go; mask: [R] which rollouts
    count (at least one) -> w: [R, T], each column summing to 1 over the masked rollouts:
    exp(-h (S - min S) / (max S - min S)), min and max over the masked ones at that t
    (equal weights where they all cost the same)."""
    m = mask[:, None]
    lo = jnp.min(jnp.where(m, S, jnp.inf), axis=0)
    hi = jnp.max(jnp.where(m, S, -jnp.inf), axis=0)
    z = jnp.where(m, (S - lo) / jnp.maximum(hi - lo, 1e-12), jnp.inf)
    e = jnp.exp(-h * z)
    return e / jnp.sum(e, axis=0)


def pi2_change(S, eps, mask, h: float):
    """The PI2 change of the commands: S: [R, T], eps: [R, T, du] the rollouts' exploration,
    mask: [R] -> du: [T, du] = sum_i w_it eps_it (pi2_weights)."""
    return jnp.einsum("rt,rtu->tu", pi2_weights(S, mask, h), eps)


def held_rollouts(config: GPSConfig, state: GPSState):
    """[N, M] the buffer slots of the sample step's rollouts: the held policy's own (with
    sample_held, those written since it was kept), and at least the newest two iterations'
    (a policy just kept has one iteration's; its predecessor's were rolled out around it)."""
    at_least = 2 * (1 + config.samples_per_iteration)
    return recent_mask(state.valid, state.count, jnp.maximum(state.count - state.held_since, at_least))


def uses_sample_step(config: GPSConfig, state: GPSState):
    """[] bool: whether this iteration's candidate is the sample-based one: once a step was
    kept (the held policy has an eval cost), the held policy
    has written at least sample_step_after iterations' rollouts (the iteration that kept it
    and every rejected one since; 1 + samples_per_iteration each), or it was itself kept as
    a sample step in the last iteration (a chain of sample steps goes on while they are
    kept; one rejected, the model's steps get their sample_step_after - 1 tries again)."""
    if config.sample_step_after == 0:
        return jnp.asarray(False)
    per_iteration = 1 + config.samples_per_iteration
    age = state.count - state.held_since
    stuck = jnp.all(age >= config.sample_step_after * per_iteration)
    # only once a step was kept: the held policy has an eval cost to be beaten there (the
    # initial one has none, and its first model steps are the run's fastest progress)
    return has_eval_cost(state) & (stuck | (state.held_by_sample & jnp.all(age <= per_iteration)))


def sample_step(problem: Problem, config: GPSConfig, state: GPSState, key):
    """The PI2 candidate from the held policy's own rollouts, every condition at once
    -> (params, opt_state, fit metrics as regress_policy's, du: [N, T, du] the change).

    The labels at each of held_rollouts' states are the held policy's commands there plus
    the condition's du_t; the other buffer slots weigh 0 in the regression. (eps is each
    rollout's command less the held policy's at its states: for its own rollouts their
    exploration, for its predecessor's the difference of the two policies too.)"""
    apply = problem.policy.apply
    X, U = state.X[:, :, :-1], state.U  # [N, M, T, dx], [N, M, T, du]
    mask = held_rollouts(config, state)  # [N, M]
    u_held = apply(state.params, X)  # [N, M, T, du]
    eps = U - u_held  # the exploration (clipped as the rig executed it)
    cost = lambda X, U: stage_costs(problem.cost, X, U)
    S = cost_to_go(jax.vmap(jax.vmap(cost))(state.X, U))  # [N, M, T]
    du = jax.vmap(lambda S, e, m: pi2_change(S, e, m, config.sample_step_h))(S, eps, mask)
    labels = u_held + du[:, None]
    dx, d_u = X.shape[-1], U.shape[-1]
    W = jnp.broadcast_to(mask[:, :, None, None, None] * jnp.eye(d_u), X.shape[:3] + (d_u, d_u))
    params, opt_state, fit = regress_policy(state.params, state.opt_state, X.reshape(-1, dx),
                                            labels.reshape(-1, d_u), key, config.policy_fit,
                                            W.reshape(-1, d_u, d_u))
    return params, opt_state, fit, du
