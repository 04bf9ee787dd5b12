"""init and one iteration: improve, collect, step rule, composed.

``make_gps(problem, config)`` binds the problem and the config to the pure functions of
this package: ``jax.jit(iteration)`` is the one compiled program per GPS iteration on a
simulator, and ``jax.vmap`` of init and iteration runs many seeds in one program
(purejaxrl's pattern). For a robot, ``gpsjax.gps.host`` jits improve and the step rule
and collects on the host.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from gpsjax.control.controller import LinearGaussianController, Trajectory
from gpsjax.gps.collect import collect, evaluate, roll
from gpsjax.gps.config import GPSConfig
from gpsjax.gps.improve import fit_dynamics, fit_local_dynamics, improve, inner_loop
from gpsjax.gps.problem import Problem
from gpsjax.gps.state import GPSState, insert_rollouts
from gpsjax.gps.step_rule import rolls_out_held, step_rule
from gpsjax.policy import init_opt_state, regress_policy


def initial_rollouts(problem: Problem, config: GPSConfig, k_eval, k_pid):
    """The initial controller's noise-free rollout (the nominal trajectory) and its
    initial_rollouts noisy ones on every condition -> X: [N, 1+R0, T+1, dx], U, errors."""
    N, R0 = problem.num_conditions, config.initial_rollouts
    ctrl = problem.initial_controller
    noise = jnp.asarray([0.0] + [config.pid_noise] * R0)
    keys = jnp.concatenate([jax.random.split(k_eval, (N, 1)), jax.random.split(k_pid, (N, R0))], 1)
    return roll(problem, config.history, ctrl, noise, ctrl(0.0).init(), problem.conditions, keys)


def init_keys(key):
    """(k_pid, k_eval, k_pol, k_dyn, k_clone, next key) of init, from the run's key."""
    return jax.random.split(key, 6)


def init(problem: Problem, config: GPSConfig, key, lam=None, eta=None) -> GPSState:
    """The initial state; lam and eta override config.lam and config.eta (may be traced).

    The policy starts as a clone of the initial controller's rollouts (regression on their
    states and commands), so the policy term means something from the first step.
    """
    keys = init_keys(key)
    X, U, _ = initial_rollouts(problem, config, keys[1], keys[0])
    return init_state(problem, config, keys, X, U, lam, eta)


def init_state(problem: Problem, config: GPSConfig, keys, X, U, lam=None, eta=None) -> GPSState:
    """The initial state from init_keys' keys and the initial rollouts X: [N, 1+R0, T+1, dx],
    U: [N, 1+R0, T, du] (the noise-free one first)."""
    N, M, T, du = problem.num_conditions, config.max_rollouts, problem.T, problem.du
    _, _, k_pol, k_dyn, k_clone, key = keys
    # the eval draws' key, folded out of the run's key so that the other streams stay as
    # they were before the eval draws existed
    eval_key = jax.random.fold_in(key, 0x5EED)
    dx = X.shape[-1]
    bX, bU = jnp.zeros((N, M, T + 1, dx)), jnp.zeros((N, M, T, du))
    bX, bU, valid, count = insert_rollouts(bX, bU, jnp.zeros((N, M), bool), jnp.zeros((N,), jnp.int32), X, U)
    params = problem.policy.init(k_pol, X[:, :, :-1], U)
    opt_state = init_opt_state(params, config.policy_fit)
    params, opt_state, _ = regress_policy(params, opt_state, X[:, :, :-1].reshape(-1, dx),
                                          U.reshape(-1, du), k_clone, config.policy_fit)
    nominal = Trajectory(X=X[:, 0], U=U[:, 0])
    dynamics, prior, _ = fit_local_dynamics(bX, bU, valid, count, k_dyn, config)
    eye = jnp.tile(jnp.eye(du), (N, T, 1, 1))
    zeros_ctrl = LinearGaussianController(K=jnp.zeros((N, T, du, dx)), k=U[:, 0], cov=eye,
                                          chol_cov=eye, inv_cov=eye)
    f64 = lambda v: jnp.full((N,), v, jnp.float64)
    return GPSState(X=bX, U=bU, valid=valid, count=count, nominal=nominal, dynamics=dynamics,
                    prior=prior, trajectory=nominal, controller=zeros_ctrl,
                    lam=f64(config.lam if lam is None else lam),
                    eta=f64(config.eta if eta is None else eta),
                    step_mult=f64(1.0), held_cost=f64(0.0),
                    # not measured until a policy is kept (NaN: never counted as within)
                    held_eval_errors=jnp.full((N, config.eval_draws), jnp.nan, jnp.float64),
                    held_since=count,  # the initial data counts as the initial policy's
                    held_by_sample=jnp.zeros((), bool),
                    eval_key=eval_key, params=params, opt_state=opt_state, key=key,
                    iteration=jnp.zeros((), jnp.int32))


def iteration_keys(state: GPSState):
    """(k_dyn, k_fit, k_roll, next key) of one iteration, from state.key."""
    return jax.random.split(state.key, 4)


def iteration(problem: Problem, config: GPSConfig, state: GPSState):
    """One GPS iteration on the simulator: improve, collect, step rule -> (state, metrics)."""
    k_dyn, k_fit, k_roll, key = iteration_keys(state)
    imp = improve(problem, config, state, k_dyn, k_fit)
    old = state.params if rolls_out_held(config) else None
    r = collect(problem, config, imp.params, k_roll, old, state.eval_key)
    return step_rule(problem, config, state, imp, r, key)


class GPSFunctions(NamedTuple):
    """make_gps's functions, bound to one problem and config. init(key, lam=None, eta=None)
    -> GPSState; iteration(state) -> (state, metrics); evaluate(params, conditions, key) ->
    errors; and the iteration's parts, for benchmarks and notebooks: fit_dynamics(state,
    key) -> (dynamics, prior, em_iterations); inner_loop(state, dynamics, key) ->
    (trajectory, controller, params, opt_state, infos, fits); collect(params, key,
    old_params=None, eval_key=None) -> collect's dict."""

    init: Callable
    iteration: Callable
    evaluate: Callable
    fit_dynamics: Callable
    inner_loop: Callable
    collect: Callable


def make_gps(problem: Problem, config: GPSConfig) -> GPSFunctions:
    """The GPS functions of problem under config (all pure and jittable)."""
    bind = lambda f: functools.partial(f, problem, config)
    return GPSFunctions(init=bind(init), iteration=bind(iteration), evaluate=bind(evaluate),
                        fit_dynamics=functools.partial(fit_dynamics, config),
                        inner_loop=bind(inner_loop), collect=bind(collect))
