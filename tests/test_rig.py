"""The rig end to end: mass balance, flow onset and stop, scale, wrist, MJX vs MuJoCo."""

import dataclasses
import re
import math

import jax
import jax.numpy as jnp
import mujoco
from jax import lax
import numpy as np
import pytest
from mujoco import mjx

from gpsjax.config import RigConfig, TaskConfig
from gpsjax.rig import scale, water, wrist
from gpsjax.rig.rig import make_rig, observe, reset, rollout, step

RIG = make_rig()
T = RIG.task_cfg.horizon


def open_loop(carry, s, t, key):
    """The commands are the carry: [T, 1]."""
    return carry, carry[t]


def tracking(ref, s, t, key):
    """Servo the wrist to the reference angles ref: [T] (a proportional loop on the encoder)."""
    return ref, jnp.reshape(1.5 * (ref[t] - s[0]), (1,))


_roll = jax.jit(lambda U, fill, key: rollout(RIG, open_loop, U, fill, key))
_roll_batch = jax.jit(jax.vmap(lambda U, fill, key: rollout(RIG, open_loop, U, fill, key)))
# One batch size for every batched open-loop rollout here (mass balance, vmap against the
# loop, the fast head against bisection): one compiled program instead of three.
B = 48
_track = jax.jit(lambda ref, fill, key: rollout(RIG, tracking, ref, fill, key))


def roll(U, fill, key=0):
    U = jnp.asarray(U, jnp.float64).reshape(T, 1)
    return _roll(U, fill, jax.random.PRNGKey(key))


def track(ref, fill, key=0):
    return _track(jnp.asarray(ref, jnp.float64), fill, jax.random.PRNGKey(key))


def test_mass_conserved_under_random_controls():
    rng = np.random.default_rng(1)
    U = rng.uniform(-1, 1, size=(B, T, 1)) + 0.4  # biased so that water does flow
    fills = jnp.asarray(rng.uniform(200, 400, size=B))
    r = _roll_batch(jnp.asarray(U), fills, jax.random.split(jax.random.PRNGKey(2), B))
    total = np.asarray(r.cup_g + r.poured)  # poured = bowl + in flight
    np.testing.assert_allclose(total, np.asarray(fills)[:, None] * np.ones_like(total), atol=1e-3)
    assert np.asarray(r.poured[:, -1]).max() > 10.0  # the test poured something
    assert np.all(np.asarray(r.cup_g) >= 0)


@pytest.mark.parametrize("fill", [220.0, 380.0])
def test_no_flow_while_held_below_onset(fill):
    onset = float(water.onset_angle(fill, RIG.rig_cfg.cup_radius_cm, RIG.rig_cfg.cup_height_cm))
    r = track(np.full(T, onset - 0.05), fill)
    assert onset - 0.06 < float(r.angle[-1])  # the wrist got there and stays, despite the load
    assert float(r.angle.max()) < onset
    assert float(r.poured[-1]) == 0.0


def test_rotating_back_stops_the_flow():
    fill = 300.0
    onset = float(water.onset_angle(fill, RIG.rig_cfg.cup_radius_cm, RIG.rig_cfg.cup_height_cm))
    ref = np.where(np.arange(T) < 8, onset + 0.1, onset - 0.3)
    r = track(ref, fill)
    poured = np.asarray(r.poured)
    assert poured[8] > 1.0  # it poured past the onset
    # back below the onset by step ~10; the excess drains within a few seconds, then nothing
    assert np.all(np.asarray(r.angle[14:]) < onset)
    assert poured[20] > poured[8]
    np.testing.assert_array_equal(poured[20:], poured[20])


def test_scale_fir_step_response_delayed_by_window():
    for W in [10, 15, 20]:
        buf = jnp.zeros(20)
        outs = []
        for i in range(30):
            buf = scale.fir_push(buf, jnp.where(i >= 5, 100.0, 0.0))
            outs.append(float(scale.fir_output(buf, W)))
        outs = np.asarray(outs)
        full = np.argmax(outs >= 100.0 - 1e-9)
        assert full - 5 == W - 1  # in full at the W-th sample after the step
        assert np.all(np.diff(outs) >= -1e-12) and outs[5] == pytest.approx(100.0 / W)


def test_scale_reading_quantized_and_noisy():
    cfg = RIG.rig_cfg
    keys = jax.random.split(jax.random.PRNGKey(0), 20000)
    r = np.asarray(jax.vmap(lambda k: scale.read(jnp.float64(42.337), k, cfg.scale_noise_g,
                                                 cfg.scale_quantum_g))(keys))
    np.testing.assert_allclose(r / cfg.scale_quantum_g, np.round(r / cfg.scale_quantum_g), atol=1e-9)
    # quantization adds q^2 / 12 of variance to the configured noise
    expect = math.sqrt(cfg.scale_noise_g**2 + cfg.scale_quantum_g**2 / 12)
    assert r.std() == pytest.approx(expect, rel=0.03)
    assert r.mean() == pytest.approx(42.337, abs=0.01)


def test_rig_reading_lags_the_bowl_by_the_window():
    """In a whole rollout the (noise-free) reading follows the bowl's mass through the
    drawn window: it equals the moving average of the bowl sampled at scale_rate_hz."""
    cfg = dataclasses.replace(RIG.rig_cfg, scale_noise_g=0.0, scale_quantum_g=1e-9)
    rig = make_rig(cfg, RIG.task_cfg)
    state = reset(rig, 300.0, jax.random.PRNGKey(3))
    W = int(state.window)
    assert cfg.window_min_samples <= W <= cfg.window_max_samples
    step_j = jax.jit(lambda s, u: step(rig, s, u))
    bowl_samples, readings = [], []
    for t in range(8):
        state = step_j(state, jnp.array([0.9 if t < 3 else 0.0]))
        readings.append(float(state.reading))
        bowl_samples.extend(np.asarray(state.fir[:10])[::-1])  # this step's 10 samples
    bowl_samples = np.concatenate([np.zeros(40), np.asarray(bowl_samples)])
    for t, rd in enumerate(readings):
        end = 40 + 10 * (t + 1)
        assert rd == pytest.approx(bowl_samples[end - W:end].mean(), abs=1e-6)
    assert readings[-1] > 1.0


def test_wrist_tracks_velocity_and_stops_at_joint_limit():
    cfg = RIG.rig_cfg
    model = RIG.model
    d = mjx.make_data(model)

    @jax.jit
    def run(d, u, water_g, n):
        """n physics steps (n traced: one program for the three phases) -> (the state after
        them, the last step's input velocity, max |actuator force| over the steps' inputs)."""
        def body(_, c):
            d, _, f = c
            return wrist.step(model, d, u, water_g, cfg), d.qvel[0], jnp.maximum(f, jnp.abs(d.actuator_force[0]))
        return jax.lax.fori_loop(0, n, body, (d, d.qvel[0], jnp.zeros_like(d.actuator_force[0])))

    d1, qv, _ = run(d, 0.4, 0.0, 100)  # 1 s, empty cup
    assert float(qv) == pytest.approx(0.4, abs=1e-3)
    # loaded by 300 g of water: tracked within the load torque / kv
    d1 = d1.replace(qvel=jnp.zeros_like(d1.qvel))
    d2, qv, f = run(d1, 0.0, 300.0, 50)
    load = float(wrist.water_torque(d2.qpos[0], 300.0, cfg))
    assert float(qv) == pytest.approx(load / cfg.actuator_kv, rel=0.05)
    assert float(f) <= cfg.torque_limit + 1e-9
    # full speed into the upper joint limit: it stops there
    d3, qv, _ = run(d2, 1.0, 0.0, 500)
    assert float(d3.qpos[0]) == pytest.approx(cfg.joint_max, abs=0.02)
    assert abs(float(qv)) < 0.02


def test_torque_limit_binds():
    cfg = dataclasses.replace(RIG.rig_cfg, torque_limit=0.05)
    model = wrist.mjx_model(cfg)
    d = mjx.make_data(model).replace(qpos=jnp.array([1.2]))

    def body(d, _):
        return wrist.step(model, d, 1.0, 400.0, cfg), (d.qvel[0], d.actuator_force[0])

    _, (qv, f) = jax.jit(lambda d: jax.lax.scan(body, d, None, length=200))(d)
    assert float(jnp.max(jnp.abs(f))) == pytest.approx(0.05, abs=1e-9)
    assert float(qv[-1]) < 0.5  # 400 g at 1.2 rad needs more than 0.05 N m: it cannot reach 1 rad/s


def test_mjx_step_matches_mujoco():
    cfg = RIG.rig_cfg
    m = wrist.mj_model(cfg)
    d = mujoco.MjData(m)
    model = RIG.model
    dx = mjx.make_data(model)
    rng = np.random.default_rng(4)
    us = rng.uniform(-1, 1, 300)
    water_g = 250.0
    step_j = jax.jit(lambda d, u: wrist.step(model, d, u, water_g, cfg))
    for u in us:
        d.ctrl[0] = u
        d.qfrc_applied[0] = float(wrist.water_torque(d.qpos[0], water_g, cfg))
        mujoco.mj_step(m, d)
        dx = step_j(dx, u)
    assert float(dx.qpos[0]) == pytest.approx(d.qpos[0], abs=1e-5)
    assert float(dx.qvel[0]) == pytest.approx(d.qvel[0], abs=1e-5)


def test_jit_equals_eager(monkeypatch):
    # two control steps of one physics substep each; eager runs every op of a substep one
    # by one, so take 250x fewer than the default (the same code: only the loop counts
    # change); two, so that the second reads the delay line the first wrote. The rig's own
    # code runs op by op; MuJoCo's mjx.step (MJX's, not this package's) runs as one compiled
    # program: op by op it took the test from 187 compiles to 677.
    rig = make_rig(dataclasses.replace(RIG.rig_cfg, physics_dt=0.05),
                   dataclasses.replace(RIG.task_cfg, horizon=2, rate_hz=20.0))
    key = jax.random.PRNGKey(5)
    U = jnp.array([[0.9], [0.7]])
    f = lambda: rollout(rig, open_loop, U, 390.0, key)
    jitted = jax.jit(f)()
    mjx_step = jax.jit(mjx.step)

    def compiled_step(model, data):
        with jax.disable_jit(False):
            return mjx_step(model, data)

    monkeypatch.setattr(mjx, "step", compiled_step)
    with jax.disable_jit():
        eager = f()
    for a, b in zip(jax.tree.leaves(jitted), jax.tree.leaves(eager)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-9)


def test_unrolled_inner_loops_roll_out_the_same():
    """Rig.unroll changes the program, not the result: the scale samples' loop unrolled by 2
    against the module's rolled program (its second use here: one compile less), on a pour past
    the onset and back. Each count reaches its own loop: the GPU's default (the 5 substeps of a
    scale sample in one loop body), also with remainders (5 substeps by 2, 10 samples by 3), in
    the jaxpr only, as the unrolling is lax.scan's (the GPU default's compile took 9.7 s here in
    the suite, the remainders' 18 s; samples by 2, 2 s); a bad unroll is refused by name."""
    U = jnp.asarray(np.where(np.arange(T) < 3, 2.0, -0.5).reshape(T, 1))
    key = jax.random.PRNGKey(8)
    assert RIG.unroll != (5, 1)
    for unroll in [(5, 1), (2, 3), (1, 2)]:
        rig = make_rig(RIG.rig_cfg, RIG.task_cfg, unroll=unroll)
        fn = lambda u, f, k: rollout(rig, open_loop, u, f, k)
        jaxpr = str(jax.make_jaxpr(fn)(U, 390.0, key))
        # each loop's scan has its own count (5 substeps, 10 samples): its unroll is the first
        # after its length, before another scan's
        for length, k in zip((5, 10), unroll):
            assert re.search(rf"length={length}\b(?:(?!length=).)*?unroll={k}\b", jaxpr, re.S), unroll
        if unroll == (1, 2):
            unrolled, rolled = jax.jit(fn)(U, 390.0, key), _roll(U, 390.0, key)
    assert float(rolled.poured[-1]) > 1.0  # the water moved
    for a, b in zip(jax.tree.leaves(rolled), jax.tree.leaves(unrolled)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="unroll"):
        make_rig(RIG.rig_cfg, RIG.task_cfg, unroll=(0, 1))


def test_make_rig_unrolls_by_the_platform_unless_told(monkeypatch):
    """make_rig's default Rig.unroll is default_unroll()'s for JAX's default backend: the
    substep loop whole on a GPU, nothing on the CPU or an unknown backend; a given one wins.
    And a loop unrolled past its length (a rig of 4 substeps under the GPU's 5) is its length."""
    from gpsjax.rig import rig as rig_module

    for backend, want in [("gpu", (5, 1)), ("cpu", (1, 1)), ("tpu", (1, 1))]:
        assert rig_module.default_unroll(backend) == want, backend
    assert rig_module.default_unroll() == rig_module.default_unroll(jax.default_backend())
    assert make_rig(RIG.rig_cfg, RIG.task_cfg).unroll == rig_module.default_unroll()
    monkeypatch.setattr(rig_module, "default_unroll", lambda: (5, 1))  # as on a GPU
    assert make_rig(RIG.rig_cfg, RIG.task_cfg).unroll == (5, 1)
    assert make_rig(RIG.rig_cfg, RIG.task_cfg, unroll=(2, 3)).unroll == (2, 3)
    monkeypatch.undo()
    f = lambda x, k: lax.fori_loop(0, 4, lambda i, c: c * 1.5 + i, x, unroll=k)
    np.testing.assert_array_equal(jax.jit(f, static_argnums=1)(2.0, 5), f(2.0, 1))


def test_vmap_over_conditions_equals_loop():
    """B lanes (the task's fills, repeated; each lane its own commands and key) against
    the single rollout, lane by lane."""
    fills = jnp.asarray(np.resize(RIG.task_cfg.fills, B))
    rng = np.random.default_rng(6)
    U = jnp.asarray(rng.uniform(-0.5, 1.0, (B, T, 1)))
    keys = jax.random.split(jax.random.PRNGKey(7), B)
    batched = _roll_batch(U, fills, keys)
    for i in [0, 4, 9, B - 1]:
        single = _roll(U[i], fills[i], keys[i])
        for a, b in zip(jax.tree.leaves(batched), jax.tree.leaves(single)):
            np.testing.assert_allclose(np.asarray(a)[i], np.asarray(b), atol=1e-9)


def test_every_leaf_of_the_reset_state_depends_on_the_fill_and_the_key():
    """_per_lane: in the jaxpr of the per-lane reset every output but the key is computed
    from the fill and from the key (so that vmap batches every carry of the rollout's loops
    from the start, over conditions (fills) and over seeds (keys); zeros_like(fill), a
    constant, once batched none). Checked by following the jaxpr's data flow from each input."""
    from conftest import jaxpr_dependents
    from gpsjax.rig.rig import _per_lane
    key = jax.random.PRNGKey(0)
    closed = jax.make_jaxpr(lambda f, k: _per_lane(reset(RIG, f, key), f, k))(300.0, key)
    out = jax.tree_util.tree_leaves_with_path(jax.eval_shape(lambda f: reset(RIG, f, key), 300.0))
    assert len(out) == len(closed.jaxpr.outvars)
    for source in closed.jaxpr.invars:
        depends = jaxpr_dependents(closed.jaxpr, [source])
        free = [jax.tree_util.keystr(path) for (path, leaf), v in zip(out, closed.jaxpr.outvars)
                if v not in depends and not jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key)]
        assert free == [], source
    # and the values are reset's own
    for a, b in zip(jax.tree.leaves(_per_lane(reset(RIG, 300.0, key), 300.0, key)),
                    jax.tree.leaves(reset(RIG, 300.0, key))):
        a, b = (jax.random.key_data(a), jax.random.key_data(b)) if jnp.issubdtype(a.dtype, jax.dtypes.prng_key) else (a, b)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_observation_layout():
    r = track(np.full(T, 1.3), 300.0, key=8)
    S = np.asarray(r.S)
    np.testing.assert_allclose(S[:, 0], np.asarray(r.angle))
    reading = RIG.task_cfg.target_g - S[:, 1]
    np.testing.assert_allclose(S[1:, 2], reading[:-1] - reading[1:], atol=1e-9)
    np.testing.assert_allclose(S[:, 3], 300.0 - reading, atol=1e-9)
    # the settled reading reports the truth within noise + quantum
    assert reading[-1] == pytest.approx(float(r.poured[-1]), abs=1.5)
    assert float(r.error) == pytest.approx(float(r.poured[-1]) - RIG.task_cfg.target_g)


BAD_RIG = [
    ("cup_radius_cm", -4.0), ("cup_height_cm", 0.0), ("discharge_coeff", 1.5),
    ("torque_limit", -1.0), ("max_velocity", 0.0), ("scale_noise_g", -0.1),
    ("physics_dt", 0.03),  # 1/20 s is not a whole number of 0.03 s steps
    ("scale_window_min_s", 0.01),  # shorter than one internal sample
    ("joint_max", 4.0), ("drop_height_cm", float("nan")), ("dtype", "float16"),
]
BAD_TASK = [("horizon", 0), ("cost", None), ("num_conditions", -3), ("target_g", 250.0),
            ("fill_min_g", 500.0), ("rate_hz", -2.0), ("pid_max_velocity", 0.0),
            ("pid_max_velocity", float("inf"))]


@pytest.mark.parametrize("field,value", BAD_RIG)
def test_invalid_rig_config_raises(field, value):
    with pytest.raises(ValueError, match=field):
        RigConfig(**{field: value})


@pytest.mark.parametrize("field,value", BAD_TASK)
def test_invalid_task_config_raises(field, value):
    with pytest.raises(ValueError, match=field):
        TaskConfig(**{field: value})


def test_fill_above_capacity_raises():
    with pytest.raises(ValueError, match="fill_max_g"):
        make_rig(RigConfig(cup_radius_cm=2.0), TaskConfig())
    with pytest.raises(ValueError, match="rate_hz"):
        make_rig(RigConfig(), TaskConfig(rate_hz=3.0))


def _aggressive_controls(B, seed):
    """Full-speed flips, tilt-and-return pours and random commands: [B, T, 1]."""
    rng = np.random.default_rng(seed)
    U = rng.uniform(-0.6, 1.0, (B, T, 1))
    U[: B // 3] = np.sign(U[: B // 3])
    k = B // 3
    U[k:2 * k] = np.where(np.arange(T)[None, :, None] < rng.integers(2, 30, (k, 1, 1)), 1.0, -1.0)
    return jnp.asarray(U), rng.uniform(50.0, 600.0, B)


def test_one_solver_iteration_solves_the_wrist_constraints():
    """The wrist's solver settings (1 CG iteration, 1 line-search step, the sparse mass
    matrix) against MuJoCo's defaults (Newton, 100 / 50, dense for one dof: the converged
    reference) on 2,500 random steps per lane, both joint limits hit. (The settings before
    2026-12-19, one Newton iteration with the dense mass matrix, agreed with both to 1e-9 rad
    when they changed; that third program is no longer compiled here.)"""
    cfg = RIG.rig_cfg
    B = 32
    U, W = _aggressive_controls(B, 12)
    U = jnp.repeat(U[..., 0], 50, axis=1)  # [B, 2500]
    fast = wrist.mj_model(cfg)
    assert (fast.opt.iterations, fast.opt.ls_iterations) == (wrist.SOLVER_ITERATIONS, wrist.SOLVER_LS_ITERATIONS)
    assert fast.opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE and fast.opt.solver == mujoco.mjtSolver.mjSOL_CG
    default = wrist.mj_model(cfg)
    default.opt.iterations, default.opt.ls_iterations = 100, 50
    default.opt.jacobian, default.opt.solver = mujoco.mjtJacobian.mjJAC_AUTO, mujoco.mjtSolver.mjSOL_NEWTON

    def traj(m):
        model = mjx.put_model(m, impl="jax")
        d0 = mjx.make_data(model)

        def one(us, w):
            return jax.lax.scan(lambda d, u: (wrist.step(model, d, u, w, cfg),) * 2, d0, us)[1].qpos[:, 0]

        return np.asarray(jax.jit(jax.vmap(one))(U, W))

    a, b = traj(fast), traj(default)
    assert (b < 1e-3).mean() > 0.02 and (b > math.pi - 1e-3).mean() > 0.001  # both limits bind
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    # they round apart where a limit binds (3e-10 rad here); in whole rollouts the grams
    # poured per step differ by 1e-11 g


def test_fast_head_rollouts_equal_bisection_rollouts(monkeypatch):
    """Whole rollouts with the Newton head against the same rollouts with the bisection
    head (the reference), same keys, aggressive commands: poured to 1e-6 g every step."""
    U, fills = _aggressive_controls(B, 13)
    keys = jax.random.split(jax.random.PRNGKey(14), B)
    fast = _roll_batch(U, jnp.asarray(fills), keys)  # the module's program (the Newton head)
    monkeypatch.setattr(water, "head", lambda th, V, R, H, guess=None: water.head_bisection(th, V, R, H))
    ref = jax.jit(jax.vmap(lambda u, f, k: rollout(RIG, open_loop, u, f, k)))(U, fills, keys)  # traced anew
    assert float(jnp.max(ref.poured)) > 400.0  # the cups pour hard
    np.testing.assert_allclose(np.diff(np.asarray(fast.poured), axis=1),
                               np.diff(np.asarray(ref.poured), axis=1), rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(fast.angle), np.asarray(ref.angle), rtol=0, atol=1e-8)


def test_a_shared_reset_key_shares_the_delay_window_and_noise():
    """rollout(..., reset_key=k): the rig's draws (the delay window, the scale's noise) come
    from k, whatever the key; k = the first half of a key's split reproduces that key's rollout."""
    U = jnp.full((T, 1), 0.3)
    k1, k2 = jax.random.PRNGKey(11), jax.random.PRNGKey(12)
    shared = jax.jit(jax.vmap(lambda k, rk: rollout(RIG, open_loop, U, 320.0, k, rk), (0, None)))
    r = shared(jnp.stack([k1, k2]), jax.random.split(k1)[0])
    np.testing.assert_array_equal(np.asarray(r.S[0]), np.asarray(r.S[1]))
    a, b = roll(U, 320.0, 11), roll(U, 320.0, 12)
    np.testing.assert_allclose(np.asarray(r.S[0]), np.asarray(a.S), atol=1e-9)
    assert np.max(np.abs(np.asarray(a.S[:, 1]) - np.asarray(b.S[:, 1]))) > 0.1  # apart: other readings
