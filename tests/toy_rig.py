"""A stand-in rig for tests of the algorithm, not of the rig: a few lines of jnp behind the
rollout_fn protocol of gpsjax.gps.problem (policy, carry0, fill, key) -> S, U, error.

GPS programs on it compile in a fraction of the MJX rig's time (XLA's compile of the
tiny GPS iteration is mostly the rig's), so the tests that do not depend on what the rig
is (the step rule, the sharding, the policy seam, the extension API) use it.
"""

from __future__ import annotations

import functools
import types
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax


class ToyRollout(NamedTuple):
    S: jax.Array  # [T+1, 4]
    U: jax.Array  # [T, 1]
    error: jax.Array


MAX_COMMAND = 1.0  # rad/s: the toy clips its command to [-1, 1]


def toy_rollout(policy, carry0, fill, key, *, T=10, dt=0.5, target=100.0):
    """A cup tilted by u, pouring in proportion to how far past 1 rad, read by a noisy scale one step late."""

    def observe(angle, read, prev):
        return jnp.stack([angle, target - read, prev - read, fill - read])

    def body(c, inp):
        angle, cup, prev, read, carry = c
        t, k = inp
        k_pol, k_scale = jax.random.split(k)
        s = observe(angle, read, prev)
        carry, u = policy(carry, s, t, k_pol)
        u = jnp.clip(jnp.reshape(u, (1,)), -MAX_COMMAND, MAX_COMMAND)
        new_angle = jnp.clip(angle + dt * u[0], 0.0, jnp.pi)
        out = 20.0 * jnp.maximum(new_angle - 1.0, 0.0) * cup / fill
        new_read = fill - cup + 0.1 * jax.random.normal(k_scale)
        return (new_angle, cup - out, read, new_read, carry), (s, u)

    zero = jnp.zeros(())
    (angle, cup, prev, read, _), (S, U) = lax.scan(
        body, (zero, fill, zero, zero, carry0), (jnp.arange(T), jax.random.split(key, T)))
    S = jnp.concatenate([S, observe(angle, read, prev)[None]])
    return ToyRollout(S=S, U=U, error=fill - cup - target)


def toy_gps(cfg, task=None):
    """gpsjax.gps.make_gps's functions for the pouring problem on the toy rig, under cfg
    (a GPSConfig) and task (default: the tiny task, T = 10, 3 fills, the full-speed
    initial PID: a slow one never pours in 5 s)."""
    from gpsjax.gps import make_gps
    from gpsjax.tasks.pouring import pouring_problem, tiny_configs

    task = tiny_configs()[1] if task is None else task
    return make_gps(pouring_problem(task, cfg, toy_rollout, MAX_COMMAND), cfg)


@functools.lru_cache(maxsize=None)
def toy_programs(cfg, task=None):
    """toy_gps(cfg, task)'s init, iteration, fit_dynamics and inner_loop under jax.jit, one set
    per (cfg, task) in this process: the tests that share a configuration trace and compile
    its programs once (a new jax.jit of the same function traces it again)."""
    fns = toy_gps(cfg, task)
    return types.SimpleNamespace(**{name: jax.jit(getattr(fns, name))
                                    for name in ("init", "iteration", "fit_dynamics", "inner_loop")})
