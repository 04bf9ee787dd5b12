"""The host rig (gpsjax.rig.host: the wrist in MuJoCo's C library, the same water and
scale, stepped from Python) against the MJX rig, and GPS with host-side collection
(gpsjax.gps.host) against the fused program, on the tiny configuration."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import gpsjax  # noqa: F401  (float64)
from gpsjax import experiment as ex
from gpsjax.config import RigConfig, TaskConfig
from gpsjax.gps import rig_policy
from gpsjax.gps.host import HostGPS, host_rollout
from gpsjax.rig.host import HostRig
from gpsjax.rig.rig import make_rig, rollout
from gpsjax.tasks.baselines import PID
from gpsjax.tasks.pouring import make_pouring, pouring_problem, tiny_configs

GRAMS = 1e-6  # the bound asked for (issue 14)


def test_host_rollouts_equal_the_mjx_rigs_on_the_same_draws():
    task = TaskConfig(horizon=20)
    rig, host = make_rig(RigConfig(), task), HostRig(RigConfig(), task)
    fills = [210.0, 300.0, 395.0]
    keys = jax.random.split(jax.random.PRNGKey(3), len(fills))
    pid = PID(dt=task.dt, noise_std=0.1)  # noisy: the policy's keys must match too
    mjx_roll = jax.jit(jax.vmap(lambda f, k: rollout(rig, pid, pid.init(), f, k)))(jnp.asarray(fills), keys)
    step = jax.jit(lambda lane, c, s, t, k: pid(c, s, t, k))
    for i, fill in enumerate(fills):
        S, U, err = host_rollout(host, step, None, pid.init(), fill, keys[i], task.horizon, 1.0)
        assert np.max(np.abs(S[:, 1:] - np.asarray(mjx_roll.S[i, :, 1:]))) <= GRAMS  # grams
        assert np.max(np.abs(S[:, 0] - np.asarray(mjx_roll.S[i, :, 0]))) <= 1e-9  # rad
        np.testing.assert_allclose(U, np.asarray(mjx_roll.U[i]), atol=1e-12)
        assert abs(err - float(mjx_roll.error[i])) <= GRAMS
        assert abs(host.poured() - float(mjx_roll.poured[i, -1])) <= GRAMS
    assert np.ptp(np.asarray(mjx_roll.error)) > 1.0  # the fills pour differently


def test_a_network_policy_rolls_out_alike():
    _, task, cfg = tiny_configs()
    pouring = make_pouring(RigConfig(), task, cfg)
    # a network with its input scaling from a spread of states like the rig's (gps.init would
    # compile the whole initial iteration for it)
    rng = np.random.default_rng(0)
    dx = 4 * cfg.history
    X = jnp.asarray(rng.normal(size=(64, dx)) * np.tile([0.5, 40.0, 5.0, 80.0], cfg.history))
    params = pouring.problem.policy.init(jax.random.PRNGKey(0), X, jnp.asarray(rng.normal(size=(64, 1))))
    key = jax.random.PRNGKey(9)
    pol = rig_policy(params, cfg.history, 0.05)
    carry0 = jnp.zeros((cfg.history, 4))
    ref = jax.jit(lambda k: rollout(pouring.rig, pol, carry0, 330.0, k))(key)
    S, U, err = host_rollout(HostRig(RigConfig(), task), jax.jit(lambda lane, c, s, t, k: pol(c, s, t, k)),
                             None, carry0, 330.0, key, task.horizon, 1.0)
    assert np.max(np.abs(S - np.asarray(ref.S))) <= GRAMS and abs(err - float(ref.error)) <= GRAMS
    np.testing.assert_allclose(U, np.asarray(ref.U), atol=1e-9)


def test_gps_with_host_side_collection_equals_the_fused_program():
    """The defaults' path (the common-draw comparison with the held policy's samples); the
    eval-draw comparison goes through the same collect_lanes / split_lanes. The fused program
    is the experiment runner's for one seed (build_programs: test_experiment's, traced and
    compiled once for the suite, kept on disk), seed 0 its only lane."""
    rig_cfg, task, cfg = tiny_configs()
    fused = ex.build_programs(rig_cfg, task, cfg, 1)
    host = HostGPS(pouring_problem(task, cfg, None, rig_cfg.max_velocity), cfg, HostRig(rig_cfg, task))
    lane = lambda tree: jax.tree.map(lambda x: x[0], tree)
    a, b = fused.init(ex.seed_keys(0, 1)), host.init(jax.random.PRNGKey(0))
    _close(lane(a), b, "init")
    for i in range(2):
        a, ma = fused.iteration(a)
        b, mb = host.iteration(b)
        ma = lane(ma)
        assert bool(ma["accepted"]) == bool(mb["accepted"])
        for k in ("errors_g", "eval_errors_g", "candidate_eval_errors_g"):
            np.testing.assert_allclose(np.asarray(mb[k]), np.asarray(ma[k]), atol=GRAMS, err_msg=f"{i} {k}")
        _close(lane(a), b, f"iteration {i + 1}")


def _close(a, b, where: str):
    """Every state leaf equal up to rounding (the fused program and the parts fuse apart)."""
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b)):
        x, y = np.asarray(jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x), \
            np.asarray(jax.random.key_data(y) if jnp.issubdtype(y.dtype, jax.dtypes.prng_key) else y)
        if np.issubdtype(x.dtype, np.floating):
            scale = max(1.0, float(np.max(np.abs(np.nan_to_num(x))))) if x.size else 1.0
            np.testing.assert_allclose(y, x, atol=1e-7 * scale, err_msg=f"{where}: {jax.tree_util.keystr(path)}")
        else:
            np.testing.assert_array_equal(y, x, err_msg=f"{where}: {jax.tree_util.keystr(path)}")
