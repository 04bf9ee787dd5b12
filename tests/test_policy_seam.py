"""The policy seam: a network is one Flax module in gpsjax/policy/network.py and one
config value (GPSConfig.network); GPS runs with the MLP as with the gated ReLU, and a
trained MLP loads (gpsjax.load_policy) and exports to NumPy as the gated ReLU does."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gpsjax  # noqa: F401  (float64)
from gpsjax import experiment as ex
from gpsjax.gps import GPSConfig
from gpsjax.policy import NETWORKS, init_policy, numpy_policy, policy_apply, policy_linearize
from gpsjax.tasks.pouring import tiny_configs
from gpsjax.trained import TrainedPolicy, load_policy
from toy_rig import toy_gps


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


@pytest.fixture(scope="module")
def mlp_iteration():
    """The tiny configuration with the MLP, on the toy rollout: (config, state after init,
    state and metrics after one iteration)."""
    rig, task, gps_cfg = tiny_configs()
    cfg = dataclasses.replace(gps_cfg, network="mlp")
    gps = toy_gps(cfg, task)
    state = jax.jit(gps.init)(jax.random.PRNGKey(0))
    new, m = jax.jit(gps.iteration)(state)
    return (rig, task, cfg), state, new, m


def test_one_gps_iteration_with_the_mlp(mlp_iteration):
    """(The default network, the gated ReLU, runs in every other GPS test.)"""
    _, state, new, m = mlp_iteration
    assert state.params.network == "mlp"
    assert int(m["nonfinite"]) == 0, m["nonfinite"]
    assert np.all(np.isfinite(np.asarray(m["errors_g"]))) and new.params.network == "mlp"
    assert int(new.iteration) == 1
    moved = jax.tree.leaves(jax.tree.map(lambda a, b: jnp.max(jnp.abs(a - b)), new.X, state.X))
    assert max(float(d) for d in moved) > 0  # the iteration's rollouts went into the buffer


def _random_mlp(rng, dx: int):
    X, U = rng.normal(size=(50, dx)) * rng.uniform(0.1, 100, dx), rng.normal(size=(50, 1))
    p = init_policy(jax.random.PRNGKey(int(rng.integers(1 << 30))), jnp.asarray(X), jnp.asarray(U),
                    network="mlp")
    # random weights, so that near the data the tanh units are neither all linear nor all saturated
    return p.replace(net=jax.tree.map(lambda a: jnp.asarray(0.3 * rng.normal(size=a.shape)), p.net)), X


def test_mlp_numpy_forward_equals_flax_apply(tmp_path):
    rng = np.random.default_rng(12)
    p, X = _random_mlp(rng, 8)
    rig, task, _ = tiny_configs()
    policy = TrainedPolicy(params=p, history=2, iteration=0, seed=0, rig_cfg=rig, task_cfg=task, config={})
    w = policy.weights()
    assert str(w["network"]) == "mlp"
    assert {"hidden_0_kernel", "hidden_0_bias", "hidden_1_kernel", "hidden_1_bias", "out_kernel",
            "out_bias"} <= set(w)
    x = np.concatenate([X + rng.normal(size=X.shape) * 3 * X.std(0), rng.normal(size=(200, 8)) * 1e3])
    want = np.asarray(policy_apply(p, jnp.asarray(x)))
    got = numpy_policy.forward(w, x)
    assert got.shape == want.shape == (len(x), 1)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * max(1.0, np.abs(want).max()))
    h = np.tanh((x[:len(X)] - w["x_mean"]) / w["x_std"] @ w["hidden_0_kernel"] + w["hidden_0_bias"])
    assert 0.2 < np.mean(np.abs(h) < 0.9) < 0.8  # the tanh is exercised, off and on its plateaus
    # through the file, as a robot reads it
    loaded = numpy_policy.NumpyPolicy.load(policy.export_npz(tmp_path / "mlp.npz"))
    np.testing.assert_allclose(numpy_policy.forward(loaded.weights, x), want, rtol=0,
                               atol=1e-12 * max(1.0, np.abs(want).max()))
    # the gated ReLU's arrays, without a network entry, still read as the gated ReLU
    gated = {k: v for k, v in TrainedPolicy(params=init_policy(jax.random.PRNGKey(0), jnp.asarray(X),
                                                                jnp.asarray(X[:, :1])),
                                             history=2, iteration=0, seed=0, rig_cfg=rig, task_cfg=task,
                                             config={}).weights().items() if k != "network"}
    assert numpy_policy.network_name(gated) == "gated_relu"
    with pytest.raises(ValueError, match="network 'transformer'"):
        numpy_policy.forward({**w, "network": np.str_("transformer")}, x)


def test_load_policy_of_an_mlp_run_round_trips(mlp_iteration, tmp_path):
    """An MLP run's checkpoint (the GPS state with a leading seed axis, as run_experiment
    writes it) loads as the MLP it saved, acts as it, and exports to NumPy."""
    (rig, task, cfg), _, new, _ = mlp_iteration
    out = tmp_path / "run"
    config = ex.experiment_config(rig, task, cfg, iterations=1, seeds=1, seed=0, eval_fills=0)
    mngr = ex._manager(out / "checkpoints", 3)  # makes the folder
    ex.write_json(out / "checkpoints" / ex.CONFIG_FILE, config)
    ex._save(mngr, 1, jax.tree.map(lambda a: a[None], new), {"rows": [], "timing": {}})
    mngr.wait_until_finished()
    mngr.close()

    policy = load_policy(out)
    assert policy.params.network == "mlp" and policy.iteration == 1 and policy.history == cfg.history
    for a, b in zip(jax.tree.leaves(policy.params), jax.tree.leaves(new.params)):
        np.testing.assert_array_equal(a, b)
    assert jax.tree.structure(policy.params) == jax.tree.structure(new.params)
    x = np.asarray(new.X[0, 0, :-1])  # states the policy met, [T, dx]
    x = np.concatenate([x, x + np.random.default_rng(0).normal(size=x.shape) * x.std(0)])
    want = np.asarray(policy_apply(new.params, jnp.asarray(x)))
    np.testing.assert_array_equal(np.asarray(policy.apply(x)), want)
    np.testing.assert_allclose(numpy_policy.forward(policy.weights(), x), want, rtol=0, atol=1e-12)
    policy.reset()
    u = policy.act(np.asarray(new.X[0, 0, 0, :4]))
    np.testing.assert_allclose(u, np.clip(want[0], -rig.max_velocity, rig.max_velocity), rtol=0, atol=1e-12)
    # a run of a network this version does not know is refused by name
    ex.write_json(out / "checkpoints" / ex.CONFIG_FILE, {**config, "gps": {**config["gps"], "network": "x"}})
    with pytest.raises(ValueError, match="gps.network='x'"):
        load_policy(out)
