"""Extending GPS touches only a task's own code: nothing in gpsjax/ is edited here.

(a) A new cost term: the pouring problem (gpsjax.tasks.pouring.pouring_problem) with its
    cost l(x, u, t) plus an extra term, defined in this file; one GPS iteration sees it.
(b) A second task: a 1-D point mass driven to the origin, with its own rollout (JAX), its
    own quadratic cost and its own initial controller, defined in this file and wired
    through the public API alone (gpsjax.gps.Problem, make_gps); its cost falls.

Each part is one compiled program (the extra term's weight is an argument of it, so the
plain cost and the extended one share the program), compiled with XLA's cheap CPU
optimization (FAST_COMPILE: a third of the compile time; the programs run in
milliseconds either way), to keep the file fast.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import gpsjax  # noqa: F401  (float64)
from gpsjax.dynamics import DynamicsConfig
from gpsjax.gps import GPSConfig, Problem, make_gps, rollout_cost
from gpsjax.policy import PolicyFitConfig
from gpsjax.tasks.pouring import pouring_problem, tiny_configs
from toy_rig import toy_rollout

FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
jit = functools.partial(jax.jit, compiler_options=FAST_COMPILE)

# ----------------------------------------------------------------------------- (a) a cost term


def with_extra_term(problem: Problem, weight) -> Problem:
    """problem with l(x, u, t) + weight * |u|^2 for t < T: a heavy price on wrist speed."""
    base, T = problem.cost, problem.T

    def cost(x, u, t):
        return base(x, u, t) + jnp.where(t < T, weight * jnp.sum(u**2), 0.0)

    return dataclasses.replace(problem, cost=cost)


def test_a_new_cost_term_changes_the_iteration():
    _, task, cfg = tiny_configs()
    plain = pouring_problem(task, cfg, toy_rollout)

    @jit
    def one_iteration(weight, key):
        gps = make_gps(with_extra_term(plain, weight), cfg)
        state = gps.init(key)
        new, m = gps.iteration(state)
        return new, m, rollout_cost(with_extra_term(plain, weight), state.X[:, :1], state.U[:, :1])

    key = jax.random.PRNGKey(0)
    s0, m0, c0 = one_iteration(0.0, key)  # weight 0: the pouring cost itself
    s1, m1, c1 = one_iteration(1e3, key)
    for m in (m0, m1):
        assert int(m["nonfinite"]) == 0, m["nonfinite"]
    # the same data (init does not use the cost), priced differently
    np.testing.assert_array_equal(s0.X[:, 0], s1.X[:, 0])
    assert np.all(np.asarray(c1) > np.asarray(c0))
    # the optimizer saw the term: iLQG's plan moves the wrist more slowly
    speed = lambda s: float(jnp.mean(jnp.abs(s.trajectory.U)))
    assert speed(s1) < 0.8 * speed(s0), (speed(s0), speed(s1))
    assert not np.allclose(np.asarray(m0["ilqg_cost_after"]), np.asarray(m1["ilqg_cost_after"]))


# ----------------------------------------------------------------------------- (b) a second task

DT, T_MASS = 0.2, 12
STARTS = (-1.0, 0.5, 1.5)  # the conditions: initial positions


class MassRollout(NamedTuple):
    S: jax.Array  # [T+1, 2] observations [position, velocity]
    U: jax.Array  # [T, 1] forces
    error: jax.Array  # [] final position (reported only)


def mass_rollout(policy, carry0, start, key):
    """A unit point mass at `start`, at rest, pushed by the policy's force for T steps (the
    force clipped to +-2, a little process noise)."""

    def step(c, inp):
        (p, v, carry), (t, k) = c, inp
        k_pol, k_noise = jax.random.split(k)
        s = jnp.stack([p, v])
        carry, u = policy(carry, s, t, k_pol)
        u = jnp.clip(jnp.reshape(u, (1,)), -2.0, 2.0)
        v_next = v + DT * u[0] + 0.01 * jax.random.normal(k_noise)
        return (p + DT * v, v_next, carry), (s, u)

    zero = jnp.zeros(())
    (p, v, _), (S, U) = jax.lax.scan(step, (start + zero, zero, carry0),
                                     (jnp.arange(T_MASS), jax.random.split(key, T_MASS)))
    return MassRollout(S=jnp.concatenate([S, jnp.stack([p, v])[None]]), U=U, error=p)


def mass_cost(x, u, t):
    """Quadratic: position and velocity (the newest observation x[:2]) and force; 10x at T."""
    p, v = x[0], x[1]
    running = p**2 + 0.1 * v**2 + 0.01 * jnp.sum(u**2)
    return jnp.where(t < T_MASS, running, 10.0 * (p**2 + v**2))


@dataclasses.dataclass(frozen=True)
class WeakPD:
    """The initial controller: a slow, underdamped PD push toward 0, with exploration noise."""

    noise_std: float = 0.0

    def init(self):
        return jnp.zeros(())

    def __call__(self, carry, s, t, key):
        u = -0.5 * s[0:1] - 0.1 * s[1:2]
        return carry, u + self.noise_std * jax.random.normal(key, (1,))


def test_a_second_task_learns_through_the_public_api():
    problem = Problem(cost=mass_cost, conditions=jnp.asarray(STARTS), T=T_MASS, du=1, obs_dim=2,
                      max_command=2.0, initial_controller=WeakPD, rollout=mass_rollout)
    cfg = GPSConfig(history=2, inner_steps=2, initial_rollouts=3, samples_per_iteration=2,
                    policy_rollouts=2, max_rollouts=12, eval_draws=2, lam=1.0, eta=1.0,
                    policy_fit=PolicyFitConfig(num_steps=50, samples_per_point=5),
                    dynamics=DynamicsConfig(em_iters=10, num_components=2, kmeans_iters=3))
    gps = make_gps(problem, cfg)
    iterations = 4

    @jit
    def run(key):
        state = gps.init(key)
        start_cost = rollout_cost(problem, state.X[:, :1], state.U[:, :1])[:, 0]  # the PD's
        state, metrics = jax.lax.scan(lambda s, _: gps.iteration(s), state, None, length=iterations)
        return start_cost, state, metrics

    start_cost, state, metrics = run(jax.random.PRNGKey(0))
    assert int(np.max(metrics["nonfinite"])) == 0, metrics["nonfinite"]
    assert int(state.iteration) == iterations and state.X.shape[-1] == 2 * cfg.history
    held = np.asarray(rollout_cost(problem, state.nominal.X[:, None], state.nominal.U[:, None])[:, 0])
    assert np.sum(held) < 0.7 * float(np.sum(start_cost)), (held, start_cost, metrics["cost"])
    cost = np.asarray(metrics["cost"])  # the kept policy's noise-free rollouts, per iteration
    assert cost[-1] < cost[0], cost
    assert np.all(np.abs(np.asarray(metrics["errors_g"][-1])) < np.abs(np.asarray(STARTS)))
