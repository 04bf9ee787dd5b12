"""GPS with its rollouts collected on the host, one at a time: the setting of a real robot.

improve and the step rule run jitted as on the simulator; collect runs here, stepping a
host rig (reset / step / observe / error, see ``gpsjax.rig.host`` for the protocol and
the pouring rig's stand-in) through the same lanes, keys and policies as
``gpsjax.gps.collect``, so that on a rig that equals the simulator the run equals the
fused program's (tests/test_host.py)::

    gps = HostGPS(problem, config, rig)     # problem.rollout may be None
    state = gps.init(key)
    for i in range(iterations):
        state, metrics = gps.iteration(state)
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from gpsjax import history
from gpsjax.gps.collect import collect_lanes, split_lanes
from gpsjax.gps.config import GPSConfig
from gpsjax.gps.core import init_keys, init_state, iteration_keys
from gpsjax.gps.improve import improve
from gpsjax.gps.problem import Problem, policy_carry, rig_policy
from gpsjax.gps.step_rule import rolls_out_held, step_rule


def host_rollout(rig, policy_step, lane, carry0, condition, key, T: int, limit: float):
    """One rollout on the host rig: policy_step(lane, carry, s, t, key) -> (carry, u), the
    keys drawn as gpsjax.rig.rig.rollout draws them -> (S: [T+1, obs_dim], U: [T, du], error)."""
    k_reset, k_policy = jax.random.split(key)
    keys = jax.random.split(k_policy, T)
    rig.reset(condition, k_reset)
    carry, S, U = carry0, [], []
    for t in range(T):
        s = jnp.asarray(rig.observe(), jnp.float64)
        carry, u = policy_step(lane, carry, s, t, keys[t])
        u = np.clip(np.reshape(np.asarray(u, np.float64), (-1,)), -limit, limit)
        rig.step(u)
        S.append(np.asarray(s))
        U.append(u)
    S.append(np.asarray(rig.observe(), np.float64))
    return np.stack(S), np.stack(U), float(rig.error())


class HostGPS:
    """init and iteration of GPS with host-side collection on `rig` (one rollout at a time)."""

    def __init__(self, problem: Problem, config: GPSConfig, rig):
        if config.open_loop_samples:
            raise ValueError(f"open_loop_samples={config.open_loop_samples}: the host collects closed loop "
                             "only (the option's noisy rollouts wait for the noise-free ones; "
                             "gpsjax.gps.collect has it)")
        self.problem, self.config, self.rig = problem, config, rig
        n, apply = config.history, problem.policy.apply
        rho = config.explore_corr
        self._policy_step = jax.jit(lambda lane, carry, s, t, k: rig_policy(lane[0], n, lane[1], apply, rho)(
            carry, s, t, k))
        ctrl = problem.initial_controller
        self._initial_step = jax.jit(lambda sd, carry, s, t, k: ctrl(sd)(carry, s, t, k))
        self._augment = jax.jit(jax.vmap(jax.vmap(lambda S: history.augment(S, n))))
        self._improve = jax.jit(functools.partial(improve, problem, config))
        self._lanes = jax.jit(functools.partial(collect_lanes, problem, config))
        self._split = jax.jit(functools.partial(split_lanes, problem, config), static_argnums=(3, 4))
        self._step_rule = jax.jit(functools.partial(step_rule, problem, config))
        self._init_state = jax.jit(functools.partial(init_state, problem, config))

    def roll(self, policy_step, lanes, carry0, keys):
        """Every (condition, lane) rollout, one at a time -> X: [N, L, T+1, dx], U, errors [N, L]."""
        p = self.problem
        L = jax.tree.leaves(lanes)[0].shape[0]
        out = [[host_rollout(self.rig, policy_step, jax.tree.map(lambda a: a[l], lanes), carry0,
                             float(p.conditions[c]), keys[c, l], p.T, p.max_command) for l in range(L)]
               for c in range(p.num_conditions)]
        S = jnp.asarray(np.array([[r[0] for r in row] for row in out]))
        U = jnp.asarray(np.array([[r[1] for r in row] for row in out]))
        err = jnp.asarray(np.array([[r[2] for r in row] for row in out]))
        return self._augment(S), U, err

    def init(self, key, lam=None, eta=None):
        """The initial state: the initial controller's rollouts on the host, then init_state."""
        k_pid, k_eval, k_pol, k_dyn, k_clone, key = keys = init_keys(key)
        N, R0 = self.problem.num_conditions, self.config.initial_rollouts
        noise = jnp.asarray([0.0] + [self.config.pid_noise] * R0)
        rkeys = jnp.concatenate([jax.random.split(k_eval, (N, 1)), jax.random.split(k_pid, (N, R0))], 1)
        X, U, _ = self.roll(self._initial_step, noise, self.problem.initial_controller(0.0).init(), rkeys)
        return self._init_state(keys, X, U, lam, eta)

    def iteration(self, state):
        """One GPS iteration: improve (jitted), collect (here), the step rule (jitted)."""
        k_dyn, k_fit, k_roll, key = iteration_keys(state)
        imp = self._improve(state, k_dyn, k_fit)
        held = rolls_out_held(self.config)
        lanes, keys = self._lanes(imp.params, k_roll, state.params if held else None, state.eval_key)
        s0 = policy_carry(self.config.history, self.problem.obs_dim, self.problem.du, self.config.explore_corr)
        X, U, err = self.roll(self._policy_step, lanes, s0, keys)
        r = self._split(X, U, err, held, True)
        return self._step_rule(state, imp, r, key)
