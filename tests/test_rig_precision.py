"""The float32 rig (RigConfig.dtype) against the float64 one on the same keys.

The float32 physics is for many-seed studies on a GPU, where the physics is bound by memory
bandwidth (BENCHMARKS.md). Its draws (the delay window, the scale's noise) are the float64
rig's, so the two differ only by the physics' rounding: bounded here on the hardest rollouts
test_rig has (full-speed flips, tilt-and-return pours, random commands; 50 to 600 g).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gpsjax.config import RigConfig, TaskConfig
from gpsjax.rig.rig import make_rig, reset, rollout, step
from test_rig import _aggressive_controls, open_loop

B, SEED = 24, 21


def _rollouts(dtype):
    rig = make_rig(RigConfig(dtype=dtype), TaskConfig())
    U, fills = _aggressive_controls(B, SEED)  # (test_rig's, for its default horizon)
    assert U.shape[1] == rig.task_cfg.horizon
    keys = jax.random.split(jax.random.PRNGKey(SEED), B)
    return jax.jit(jax.vmap(lambda u, f, k: rollout(rig, open_loop, u, f, k)))(U, jnp.asarray(fills), keys)


def test_float32_physics_traces_no_float64_op():
    """The physics substeps of a float32 rig (MJX's step, the water, the fall) are float32
    throughout: under gpsjax's 64-bit mode MJX's own constants promoted a third of a float32
    model's step to float64 before the physics was traced with the mode off."""
    rig = make_rig(RigConfig(dtype="float32"), TaskConfig())
    state = reset(rig, 300.0, jax.random.PRNGKey(0))
    assert state.data.qpos.dtype == jnp.float32 and state.cup_g.dtype == jnp.float32
    jaxpr = jax.make_jaxpr(lambda s: step(rig, s, jnp.float64(0.5)))(state).jaxpr
    loops = [e for e in jaxpr.eqns if e.primitive.name in ("scan", "while")]  # the scale samples
    assert len(loops) == 1 and "f32" in str(loops[0]) and "f64" not in str(loops[0])


def test_float32_rollouts_stay_within_a_bound_of_float64():
    a, b = _rollouts("float64"), _rollouts("float32")
    for x in (b.S, b.poured, b.angle, b.cup_g, b.error):
        assert x.dtype == jnp.float64  # what the learner sees, in its precision
    poured = np.asarray(a.poured)
    assert poured[:, -1].max() > 400.0 and (np.diff(poured, axis=1) > 1.0).mean() > 0.1  # they pour hard
    d = lambda x, y: np.abs(np.asarray(x) - np.asarray(y))
    # measured at 2026-12-22: 1.2e-3 g poured, 7e-6 rad, 3e-4 g at T; a reading rounds to the
    # other side of a 0.1 g step where the bowls differ by that
    assert d(a.poured, b.poured).max() < 1e-2 and d(a.error, b.error).max() < 1e-2
    assert d(a.angle, b.angle).max() < 1e-4 and d(a.cup_g, b.cup_g).max() < 1e-2
    readings = d(a.S[..., 1], b.S[..., 1])
    assert readings.max() < RigConfig().scale_quantum_g + 1e-3 and (readings > 1e-3).mean() < 0.01


def test_the_host_rig_refuses_float32():
    from gpsjax.rig.host import HostRig

    with pytest.raises(ValueError, match="dtype='float32'"):
        HostRig(RigConfig(dtype="float32"), TaskConfig())


def test_the_float32_head_converges_in_a_few_steps_to_float64s():
    """The head's Newton loop in float32 on random angles, volumes and guesses near the root:
    within 2e-3 of the float64 head, and no lane runs long (vmapped, every lane waits for the
    slowest: with a tolerance of 8 eps, 23 of these lanes ran to the cap of 48)."""
    from gpsjax.rig import water

    R, H, n = 4.0, 12.0, 20_000
    rng = np.random.default_rng(3)
    theta, V = rng.uniform(0.2, 3.0, n), rng.uniform(1.0, 600.0, n)
    ref = np.asarray(jax.vmap(lambda t, v: water.head(t, v, R, H))(jnp.asarray(theta), jnp.asarray(V)))
    guess = ref * (1 + 0.01 * rng.standard_normal(n))
    with jax.enable_x64(False):
        args = [jnp.asarray(a, jnp.float32) for a in (theta, V, guess)]
        h, steps = jax.vmap(lambda t, v, g: water.head_steps(t, v, R, H, g))(*args)
    assert h.dtype == jnp.float32 and (ref > 0.1).mean() > 0.3  # most lanes pour
    assert np.max(np.abs(np.asarray(h, np.float64) - ref) / np.maximum(ref, 1e-3)) < 2e-3
    assert int(np.max(steps)) <= 6
