"""The exploration noise of the learner's rollouts (gpsjax.gps.problem.history_policy):
independent per step, or an AR(1) process (GPSConfig.explore_corr) checked against its
recursion in float64 NumPy on the same draws, its stationary moments, and the lanes that
collect runs."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gpsjax  # noqa: F401  (float64)
from gpsjax.gps import GPSConfig, Problem, collect, history_policy, policy_carry
from gpsjax.gps.problem import PolicyNetwork
from gpsjax.tasks.pouring import tiny_configs
from toy_rig import ToyRollout

T, OBS = 40, 4


def _noise(rho, std, keys, n=2, action=lambda x, t: jnp.full((1,), 0.3)):
    """The commands of history_policy(action, n, std, rho) over T steps from zero
    observations, one sequence per key: [K, T]."""
    pol = history_policy(action, n, std, rho)

    def run(key):
        ks = jax.random.split(key, T)
        _, U = jax.lax.scan(lambda c, tk: pol(c, jnp.zeros(OBS), tk[0], tk[1]),
                            policy_carry(n, OBS, 1, rho), (jnp.arange(T), ks))
        return U[:, 0]

    return np.asarray(jax.jit(jax.vmap(run))(keys)), keys


def _xi(keys):
    """The standard normal draws the policy makes: [K, T]."""
    ks = jax.vmap(lambda k: jax.random.split(k, T))(keys)
    return np.asarray(jax.vmap(jax.vmap(lambda k: jax.random.normal(k, (1,))[0]))(ks))


@pytest.mark.parametrize("rho", [0.0, 0.4, 0.9])
def test_noise_is_the_ar1_recursion_of_the_policys_draws(rho):
    std, keys = 0.05, jax.random.split(jax.random.PRNGKey(1), 7)
    U, _ = _noise(rho, std, keys)
    xi = _xi(keys)
    eps = np.empty_like(xi)  # the recursion in float64 NumPy
    eps[:, 0] = xi[:, 0]
    for t in range(1, T):
        eps[:, t] = rho * eps[:, t - 1] + np.sqrt(1 - rho**2) * xi[:, t]
    np.testing.assert_allclose(U, 0.3 + std * eps, rtol=0, atol=1e-14)


def test_stationary_moments():
    rho, std = 0.75, 0.05
    U, _ = _noise(rho, std, jax.random.split(jax.random.PRNGKey(2), 4000))
    e = (U - 0.3) / std
    # unit variance at every step (the first included), correlation rho^k at lag k
    np.testing.assert_allclose(e.var(0), 1.0, atol=0.12)
    assert abs(e[:, 0].var() - 1.0) < 0.1
    for k in (1, 3):
        c = np.mean(e[:, k:] * e[:, :-k]) / np.mean(e**2)
        assert abs(c - rho**k) < 0.02, (k, c)


def test_config_refuses_a_correlation_outside_0_1():
    for bad in (1.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="explore_corr"):
            GPSConfig(explore_corr=bad)


def test_collect_runs_the_correlated_noise_on_the_noisy_lanes():
    """collect's noisy lanes under explore_corr (a rollout that records the raw commands
    from zero observations): the noise-free lane has none, the noisy ones the AR(1)
    correlation; the noise-free lane is the same as with independent noise."""
    _, task, cfg0 = tiny_configs()
    S = 300
    cfg = dataclasses.replace(cfg0, samples_per_iteration=S, explore_corr=0.8, explore_std=0.1)

    def rollout(policy, carry0, fill, key):
        ks = jax.random.split(key, T)
        _, U = jax.lax.scan(lambda c, tk: policy(c, jnp.zeros(OBS), tk[0], tk[1]), carry0,
                            (jnp.arange(T), ks))
        return ToyRollout(S=jnp.zeros((T + 1, OBS)) + fill, U=U, error=jnp.zeros(()))

    net = PolicyNetwork()
    rng = np.random.default_rng(0)
    params = net.init(jax.random.PRNGKey(0), jnp.asarray(rng.normal(size=(32, OBS * cfg.history))),
                      jnp.asarray(rng.normal(size=(32, 1))))
    problem = Problem(cost=lambda x, u, t: 0.0, conditions=jnp.asarray([1.0, 2.0]), T=T, du=1, obs_dim=OBS,
                      max_command=1.0, initial_controller=None, policy=net, rollout=rollout)
    key = jax.random.PRNGKey(4)
    r = collect(problem, cfg, params, key)
    r0 = collect(problem, dataclasses.replace(cfg, explore_corr=0.0), params, key)
    U = np.asarray(r["U"][..., 0])  # [N, 1 + S, T]
    base = U[:, :1]
    assert np.all(base == base[..., :1])  # noise-free: the constant action
    np.testing.assert_array_equal(base, np.asarray(r0["U"][:, :1, :, 0]))
    e = (U[:, 1:] - base) / cfg.explore_std
    assert abs(e.var() - 1.0) < 0.05
    lag1 = np.mean(e[..., 1:] * e[..., :-1]) / np.mean(e**2)
    assert abs(lag1 - 0.8) < 0.03, lag1
    e0 = (np.asarray(r0["U"][:, 1:, :, 0]) - base) / cfg.explore_std
    assert abs(np.mean(e0[..., 1:] * e0[..., :-1]) / np.mean(e0**2)) < 0.03  # independent


def test_open_loop_samples_replay_the_noise_free_commands_with_the_noise():
    """GPSConfig.open_loop_samples on a toy rollout whose observations integrate the (clipped)
    commands (so a closed-loop policy's commands follow its state): each noisy lane's commands are its
    policy's noise-free lane's plus explore_std times the draws of its own key (computed by
    hand from collect_lanes' keys), the candidate's and, with sample_held, the held policy's;
    every noise-free lane and the eval rollouts are those of the option off, whose noisy lanes
    do not have that form; with 1 of S only the first noisy lane of each policy is open loop."""
    _, task, cfg0 = tiny_configs()
    S, D = 3, 2
    cfg = dataclasses.replace(cfg0, samples_per_iteration=S, explore_std=0.1, eval_draws=D, sample_held=True,
                              open_loop_samples=S)

    def rollout(policy, carry0, fill, key):
        def step(c, tk):
            carry, s = c
            carry, u = policy(carry, s, tk[0], tk[1])
            v = jnp.clip(u, -1.0, 1.0)  # the state moves by the clipped command (bounded); U records u
            return (carry, s + jnp.concatenate([v, 0.1 * v, jnp.zeros(OBS - 2)])), (s, u)
        s0 = jnp.zeros(OBS).at[3].set(fill)
        (_, sT), (Ss, U) = jax.lax.scan(step, (carry0, s0), (jnp.arange(T), jax.random.split(key, T)))
        return ToyRollout(S=jnp.concatenate([Ss, sT[None]]), U=U, error=sT[0])

    net = PolicyNetwork()
    rng = np.random.default_rng(1)
    init = lambda k: net.init(jax.random.PRNGKey(k), jnp.asarray(rng.normal(size=(32, OBS * cfg.history))),
                              jnp.asarray(rng.normal(size=(32, 1))))
    params, old = init(0), init(1)
    problem = Problem(cost=lambda x, u, t: jnp.sum(x**2), conditions=jnp.asarray([1.0, 2.0]), T=T, du=1,
                      obs_dim=OBS, max_command=1.0, initial_controller=None, policy=net, rollout=rollout)
    key, ekey = jax.random.PRNGKey(4), jax.random.PRNGKey(5)
    r = jax.jit(lambda: collect(problem, cfg, params, key, old, ekey))()
    r0 = jax.jit(lambda: collect(problem, dataclasses.replace(cfg, open_loop_samples=0), params, key, old, ekey))()
    from gpsjax.gps.collect import collect_lanes
    _, keys = collect_lanes(problem, cfg, params, key, old, ekey)  # [N, L]
    xi = np.stack([_xi(keys[c]) for c in range(2)])  # [N, L, T]: each lane's draws
    for U, U0, lanes in ((r["U"], r0["U"], range(1, 1 + S)), (r["old"][1], r0["old"][1], range(2 + S, 2 + 2 * S))):
        U, U0 = np.asarray(U[..., 0]), np.asarray(U0[..., 0])
        np.testing.assert_array_equal(U[:, 0], U0[:, 0])  # the noise-free lane
        np.testing.assert_allclose(U[:, 1:], U[:, :1] + cfg.explore_std * xi[:, list(lanes)], rtol=0, atol=1e-12)
        assert np.max(np.abs(U0[:, 1:] - U0[:, :1] - cfg.explore_std * xi[:, list(lanes)])) > 1e-3
    # one of S: that lane open loop, the other noisy lanes those of the option off
    r1 = jax.jit(lambda: collect(problem, dataclasses.replace(cfg, open_loop_samples=1), params, key, old, ekey))()
    for U1, U, U0 in ((r1["U"], r["U"], r0["U"]), (r1["old"][1], r["old"][1], r0["old"][1])):
        np.testing.assert_array_equal(np.asarray(U1[:, :2]), np.asarray(U[:, :2]))
        np.testing.assert_array_equal(np.asarray(U1[:, 2:]), np.asarray(U0[:, 2:]))
    np.testing.assert_array_equal(np.asarray(r["X"][:, 0]), np.asarray(r0["X"][:, 0]))
    np.testing.assert_array_equal(np.asarray(r["eval_errors"]), np.asarray(r0["eval_errors"]))
    np.testing.assert_array_equal(np.asarray(r["old"][2]), np.asarray(r0["old"][2]))


def test_open_loop_samples_is_refused_on_the_host():
    from gpsjax.gps.host import HostGPS

    _, _, cfg = tiny_configs()
    with pytest.raises(ValueError, match="open_loop_samples=1"):
        HostGPS(None, dataclasses.replace(cfg, open_loop_samples=1), None)
    for bad in (-1, cfg.samples_per_iteration + 1, True, 1.5):
        with pytest.raises(ValueError, match="open_loop_samples"):
            dataclasses.replace(cfg, open_loop_samples=bad)
