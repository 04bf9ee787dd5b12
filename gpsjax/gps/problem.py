"""The problem the learner is written against, and the policies it hands to a rollout.

A :class:`Problem` is everything GPS needs to know about a task: the cost, the
conditions, the sizes, the command limit, the initial controller, the policy network
and, for a simulator, the rollout. ``gpsjax.tasks.pouring`` builds the pouring one;
nothing in the learner (dynamics/, control/, policy/, gps/) knows of the rig or the task.

Policies, as a rollout runs them: ``policy(carry, s: [obs_dim], t, key) -> (carry, u:
[du])`` with ``policy.init()`` or a separate initial carry. The learner's own policies
(:func:`history_policy`) carry the history ``[n, obs_dim]`` of observations and act on
the augmented state ``x = [s_t, ..., s_{t-n+1}]`` (``gpsjax.history``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp

from gpsjax import history
from gpsjax.control.cost import total_cost
from gpsjax.policy import init_policy, policy_apply


@dataclasses.dataclass(frozen=True)
class PolicyNetwork:
    """The policy as a factory: init(key, X: [..., dx], U: [..., du]) -> params (its
    normalization from the data); apply(params, x: [dx]) -> u: [du]."""

    init: Callable = init_policy
    apply: Callable = policy_apply


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """What GPS is solved for (N conditions, horizon T).

    cost: l(x: [n obs_dim], u: [du], t) -> [] on the augmented state; t == T is the
        terminal step (u ignored); t may be traced.
    conditions: [N] one value per condition, passed to rollout (the pouring task: fills, g).
    T, du, obs_dim: the horizon, the command's and the observation's sizes.
    max_command: the rig executes commands clipped to +-max_command (the policy's
        regression labels are clipped to it).
    initial_controller: noise_std -> a policy with .init() (the data's first controller).
    policy: the network (:class:`PolicyNetwork`).
    rollout: rollout(policy, carry0, condition, key) -> (S: [T+1, obs_dim], U: [T, du],
        error: []) with attributes S, U, error (error is reported, never learned from); it
        is vmapped over lanes whose policies have traced parameters. None for a problem
        whose rollouts run on the host (``gpsjax.gps.host``).
    """

    cost: Callable
    conditions: jax.Array
    T: int
    du: int
    obs_dim: int
    max_command: float
    initial_controller: Callable
    policy: PolicyNetwork = PolicyNetwork()
    rollout: Optional[Callable] = None

    @property
    def num_conditions(self) -> int:
        return int(self.conditions.shape[0])


def history_policy(action, n: int, noise_std=0.0, noise_corr: float = 0.0):
    """A rig policy from action(x: [obs_dim n], t) -> u: [du] on the augmented state.

    The carry is the history [n, obs_dim] of observations, padded at t = 0 with copies of
    s_0 (gpsjax.history); noise_std adds Gaussian exploration noise to u. With noise_corr
    = rho > 0 (a Python float in [0, 1)) the noise is a stationary AR(1) process, eps_t =
    rho eps_{t-1} + sqrt(1 - rho^2) xi_t (eps_0 = xi_0, every eps_t of unit variance), and
    the carry is (history, eps_{t-1}: [du]): see :func:`policy_carry`.
    """
    def act(hist, s, t, key):  # -> (history, noise-free command, standard normal draw)
        hist = jnp.where(t == 0, history.init_history(s, n), history.push(hist, s))
        u = action(history.flatten(hist), t)
        return hist, u, jax.random.normal(key, u.shape, u.dtype)

    if noise_corr == 0.0:
        def policy(hist, s, t, key):
            hist, u, xi = act(hist, s, t, key)
            return hist, u + noise_std * xi

        return policy
    rho = float(noise_corr)

    def correlated(carry, s, t, key):
        hist, u, xi = act(carry[0], s, t, key)
        eps = jnp.where(t == 0, xi, rho * carry[1] + (1.0 - rho**2) ** 0.5 * xi)
        return (hist, eps), u + noise_std * eps

    return correlated


def policy_carry(n: int, obs_dim: int, du: int, noise_corr: float = 0.0):
    """The initial carry of history_policy(..., n, noise_corr=noise_corr): zeros [n, obs_dim],
    and with noise_corr > 0 the pair (that, zeros [du]) (the values are not read at t = 0)."""
    hist = jnp.zeros((n, obs_dim))
    return hist if noise_corr == 0.0 else (hist, jnp.zeros((du,)))


def rig_policy(params: Any, n: int, noise_std=0.0, apply: Callable = policy_apply, noise_corr: float = 0.0):
    """The network policy as the rig runs it (noise_corr: history_policy's)."""
    return history_policy(lambda x, t: apply(params, x), n, noise_std, noise_corr)


def open_loop_policy(U, n: int, noise_std=0.0, noise_corr: float = 0.0):
    """The commands U: [T, du] played whatever the state (no feedback), as a rig policy with
    history_policy's carry and exploration noise."""
    return history_policy(lambda x, t: U[t], n, noise_std, noise_corr)


def rollout_cost(problem: Problem, X, U):
    """The summed cost of rollouts X: [N, L, T+1, dx], U: [N, L, T, du] -> [N, L]."""
    return jax.vmap(jax.vmap(lambda X, U: total_cost(problem.cost, X, U)))(X, U)
