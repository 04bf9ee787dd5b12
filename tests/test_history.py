"""History augmentation against a NumPy reference; the baselines' formulas."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gpsjax import history
from gpsjax.tasks.baselines import PID


def augment_ref(S, n):
    T1, ds = S.shape
    X = np.zeros((T1, n * ds))
    for t in range(T1):
        for j in range(n):
            X[t, j * ds:(j + 1) * ds] = S[max(t - j, 0)]
    return X


@pytest.mark.parametrize("n", [1, 2, 4, 7])
def test_augment_matches_reference(n):
    S = np.random.default_rng(n).normal(size=(11, 4))
    X = np.asarray(history.augment(jnp.asarray(S), n))
    np.testing.assert_array_equal(X, augment_ref(S, n))
    np.testing.assert_array_equal(np.asarray(jax.jit(history.augment, static_argnums=1)(S, n)), X)


def test_push_agrees_with_augment():
    S = jnp.asarray(np.random.default_rng(0).normal(size=(9, 4)))
    h = history.init_history(S[0], 4)
    for t in range(9):
        if t > 0:
            h = history.push(h, S[t])
        np.testing.assert_array_equal(np.asarray(history.flatten(h)), np.asarray(history.augment(S, 4)[t]))


def test_bad_history_raises():
    with pytest.raises(ValueError, match="n=0"):
        history.augment(jnp.zeros((3, 4)), 0)


def test_pid_formula():
    pid = PID(kp=0.01, ki=0.002, kd=0.03, dt=0.5, max_velocity=10.0)
    carry = pid.init()
    es = [100.0, 95.0, 80.0, 60.0]
    integ, prev = 0.0, es[0]
    for e in es:
        carry, u = pid(carry, jnp.array([0.0, e, 0.0, 0.0]), 0, jax.random.PRNGKey(0))
        integ += e * 0.5
        assert float(u[0]) == pytest.approx(0.01 * e + 0.002 * integ + 0.03 * (e - prev) / 0.5)
        prev = e


def test_pid_noise_and_clip():
    pid = PID(noise_std=0.3)
    keys = jax.random.split(jax.random.PRNGKey(1), 4000)
    s = jnp.array([0.0, 10.0, 0.0, 0.0])
    us = np.asarray(jax.vmap(lambda k: pid(pid.init(), s, 0, k)[1][0])(keys))
    assert us.mean() == pytest.approx(pid.kp * 10.0, abs=0.02) and us.std() == pytest.approx(0.3, rel=0.05)
    big = PID()(PID().init(), jnp.array([0.0, 1e4, 0.0, 0.0]), 0, keys[0])[1]
    assert float(big[0]) == pid.max_velocity
    # saturated (0.4 rad/s of command, a 0.1 limit): by default the noise is clipped with the
    # command, every command the limit but for a 0.1 % tail; with noise_after_limit the
    # commands spread by noise_std around the limit (the initial rollouts' exploration)
    s100 = jnp.array([0.0, 100.0, 0.0, 0.0])
    for after in (False, True):
        slow = PID(noise_std=0.1, max_velocity=0.1, noise_after_limit=after)
        sat = np.asarray(jax.vmap(lambda k: slow(slow.init(), s100, 0, k)[1][0])(keys))
        if after:
            assert sat.mean() == pytest.approx(0.1, abs=0.01) and sat.std() == pytest.approx(0.1, rel=0.05)
        else:
            assert np.mean(sat == 0.1) > 0.99 and sat.max() == 0.1


def test_initial_pid_limit_is_the_tasks_or_the_rigs():
    """task.pid_max_velocity limits the data's first controller and the PID baseline alike,
    at most the rig's limit; None keeps the rig's. A full-scale error commands the limit."""
    from gpsjax.config import RigConfig, TaskConfig
    from gpsjax.gps import GPSConfig
    from gpsjax.tasks.pouring import baseline_controllers, pouring_problem

    s = jnp.array([0.0, 1e4, 0.0, 0.0])
    for limit, want in ((None, 0.8), (0.1, 0.1), (2.0, 0.8)):
        task, rig = TaskConfig(pid_max_velocity=limit), RigConfig(max_velocity=0.8)
        first = pouring_problem(task, GPSConfig(), None, max_velocity=rig.max_velocity).initial_controller(0.0)
        base = baseline_controllers(rig, task)["PID"]
        for pid in (first, base):
            assert float(pid(pid.init(), s, 0, jax.random.PRNGKey(0))[1][0]) == pytest.approx(want)
            assert float(pid(pid.init(), -s, 0, jax.random.PRNGKey(0))[1][0]) == pytest.approx(-want)
            assert pid.noise_after_limit is False
    after = pouring_problem(TaskConfig(pid_noise_after_limit=True), GPSConfig(), None).initial_controller(0.1)
    assert after.noise_after_limit is True and after.noise_std == 0.1
