"""The policy seam: a network is one Flax module in gpsjax/policy/network.py and one
config value (GPSConfig.network); GPS runs with the MLP as with the gated ReLU."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gpsjax  # noqa: F401  (float64)
from gpsjax.gps import GPSConfig, make_gps
from gpsjax.policy import NETWORKS, init_policy, policy_apply, policy_linearize
from gpsjax.tasks.pouring import pouring_problem, tiny_configs
from test_sharding import toy_rollout


def test_the_mlp_is_a_policy_network():
    X = jax.random.normal(jax.random.PRNGKey(0), (30, 8))
    U = jax.random.normal(jax.random.PRNGKey(1), (30, 1))
    p = init_policy(jax.random.PRNGKey(2), X, U, network="mlp")
    assert p.network == "mlp" and set(p.net["params"]) == {"hidden_0", "hidden_1", "out"}
    assert policy_apply(p, X).shape == (30, 1)
    u, J = policy_linearize(p, X[0])
    assert u.shape == (1,) and J.shape == (1, 8)
    assert init_policy(jax.random.PRNGKey(2), X, U).network == "gated_relu"  # the default
    with pytest.raises(ValueError, match="network"):
        init_policy(jax.random.PRNGKey(2), X, U, network="transformer")
    with pytest.raises(ValueError, match="network"):
        GPSConfig(network="transformer")
    assert set(NETWORKS) >= {"gated_relu", "mlp"}


@pytest.mark.parametrize("network", ["mlp"])  # the default network: every other GPS test
def test_one_gps_iteration_with_the_network(network):
    _, task, gps_cfg = tiny_configs()
    cfg = dataclasses.replace(gps_cfg, network=network)
    gps = make_gps(pouring_problem(task, cfg, toy_rollout), cfg)
    state = jax.jit(gps.init)(jax.random.PRNGKey(0))
    assert state.params.network == network
    new, m = jax.jit(gps.iteration)(state)
    assert int(m["nonfinite"]) == 0, m["nonfinite"]
    assert np.all(np.isfinite(np.asarray(m["errors_g"]))) and new.params.network == network
    assert int(new.iteration) == 1
    moved = jax.tree.leaves(jax.tree.map(lambda a, b: jnp.max(jnp.abs(a - b)), new.X, state.X))
    assert max(float(d) for d in moved) > 0  # the iteration's rollouts went into the buffer
