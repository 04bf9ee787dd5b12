"""The pouring rig: state pytree, reset / step / observe, and T-step rollouts.

The rig is what GPS sees of the world: a 4-D observation at 2 Hz, a wrist
velocity command, and a rollout's ground truth reported apart. It is a small
protocol -- `reset(rig, fill, key) -> state`, `step(rig, state, u) -> state`,
`observe(rig, state) -> s`, `ground_truth(state) -> grams poured` -- and
`rollout` is written against it only, so another simulator can stand in.

The observation (the paper's state), s: [4]
    s[0] wrist angle (rad; 0 upright, pi inverted), from the joint encoder;
    s[1] grams remaining to the target: target - scale reading;
    s[2] its change since the last control step: reading_{t-1} - reading_t;
    s[3] grams in the cup as the robot knows it: fill - scale reading,
         as delayed as the scale.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax
from mujoco import mjx

from gpsjax.config import RigConfig, TaskConfig, check_compatible, samples_per_control
from gpsjax.rig import scale, water, wrist

OBS_DIM = 4


@struct.dataclass
class Rig:
    """The MJX model with the configs it was built from (static).

    unroll: (substeps, samples), how many iterations of the step's two inner loops (the
    physics substeps of a scale sample, the scale samples of a control step) one loop body
    holds (lax.fori_loop's unroll). The results do not depend on it (tests/test_rig.py), only
    the program's size and, on a GPU where a small batch is bound by the loops' sequential
    depth, its speed (`experiments/bench_rig.py --unroll`; make_rig's default: default_unroll).
    """

    model: Any
    rig_cfg: RigConfig = struct.field(pytree_node=False)
    task_cfg: TaskConfig = struct.field(pytree_node=False)
    unroll: tuple[int, int] = struct.field(pytree_node=False, default=(1, 1))


@struct.dataclass
class RigState:
    data: Any  # mjx.Data of the wrist
    cup_g: jax.Array  # water in the cup
    head_cm: jax.Array  # the water's head over the lip in the last physics step (Newton's next guess)
    fall: jax.Array  # [fall_steps] grams in flight, the next to land first
    bowl_g: jax.Array  # water that has landed
    fir: jax.Array  # [window_max_samples] internal scale samples, newest first
    window: jax.Array  # int: this rollout's FIR window, in internal samples
    reading: jax.Array  # the latest 2 Hz scale reading (g)
    prev_reading: jax.Array
    fill: jax.Array  # the known initial fill (g)
    key: jax.Array
    t: jax.Array  # control steps taken


# Rig.unroll where make_rig is not given one, by JAX's default backend. On a GPU a small batch
# is bound by the loops' sequential depth: the 5 substeps of a scale sample in one loop body
# took one seed's GPS iteration from 0.30 to 0.27 s on an H200, 1,024 seeds' within 1 %, for
# 6-7 s more compile: a cold 40-iteration run of one seed loses, a warm one (pour.py's
# compilation cache) gains (BENCHMARKS.md, 2026-12-21). On the CPU it gained nothing and
# doubled the rig's compile (benchmarks/rig_unroll.md).
PLATFORM_UNROLL = {"gpu": (5, 1)}


def default_unroll(backend: str | None = None) -> tuple[int, int]:
    """Rig.unroll for the backend (default: JAX's default backend): PLATFORM_UNROLL's, else (1, 1)."""
    return PLATFORM_UNROLL.get(jax.default_backend() if backend is None else backend, (1, 1))


def make_rig(rig_cfg: RigConfig = RigConfig(), task_cfg: TaskConfig = TaskConfig(),
             unroll: tuple[int, int] | None = None) -> Rig:
    """The rig of rig_cfg and task_cfg; unroll: Rig.unroll (None: default_unroll())."""
    check_compatible(rig_cfg, task_cfg)
    unroll = default_unroll() if unroll is None else unroll
    if not (isinstance(unroll, tuple) and len(unroll) == 2
            and all(isinstance(k, int) and not isinstance(k, bool) and k >= 1 for k in unroll)):
        raise ValueError(f"unroll={unroll!r}: must be a pair of ints >= 1 (substeps, samples)")
    model = wrist.mjx_model(rig_cfg)
    if rig_cfg.dtype != "float64":  # (every leaf of MJX's model is a jax.Array)
        dtype = jnp.dtype(rig_cfg.dtype)
        model = jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, model)
    return Rig(model=model, rig_cfg=rig_cfg, task_cfg=task_cfg, unroll=unroll)


def _precision(rig: Rig):
    """The context the physics is traced in: JAX's 64-bit mode off for a float32 rig, so that
    MJX's own constants (jnp.eye, jnp.zeros) are float32 too and no op promotes the physics
    back to float64 (under the 64-bit mode gpsjax runs in, a third of a float32 model's step
    did)."""
    return jax.enable_x64(rig.rig_cfg.dtype == "float64")


def _dtype(rig: Rig):
    return jnp.dtype(rig.rig_cfg.dtype)


def reset(rig: Rig, fill, key) -> RigState:
    """An upright cup holding `fill` grams, an empty bowl and a settled, tared scale."""
    cfg, dtype = rig.rig_cfg, _dtype(rig)
    k_window, k_read, key = jax.random.split(key, 3)
    # the random draws in float64 and int64 whatever the physics' precision, so that a
    # float32 rig draws the same delay window and noise as the float64 one on the same key
    window = scale.draw_window(k_window, cfg.window_min_samples, cfg.window_max_samples).astype(jnp.int32)
    reading = scale.read(jnp.zeros((), jnp.float64), k_read, cfg.scale_noise_g, cfg.scale_quantum_g).astype(dtype)
    fill = jnp.asarray(fill).astype(dtype)
    with _precision(rig):
        data = mjx.make_data(rig.model)
        data = data.replace(qpos=jnp.full_like(data.qpos, cfg.joint_min))
        zero = jnp.zeros((), dtype)
        return RigState(data=data, cup_g=fill, head_cm=zero, fall=jnp.zeros((cfg.fall_steps,), dtype),
                        bowl_g=zero, fir=jnp.zeros((cfg.window_max_samples,), dtype), window=window,
                        reading=reading, prev_reading=reading, fill=fill, key=key,
                        t=jnp.zeros((), jnp.int32))


def _physics_step(rig: Rig, state: RigState, u) -> RigState:
    cfg = rig.rig_cfg
    data = wrist.step(rig.model, state.data, u, state.cup_g, cfg)
    poured, h = water.outflow_and_head(
        data.qpos[0], state.cup_g, cfg.physics_dt, cfg.cup_radius_cm, cfg.cup_height_cm,
        cfg.discharge_coeff, cfg.gravity_cm_s2, cfg.head_threshold_cm, guess=state.head_cm,
    )
    fall, landed = scale.fall_push(state.fall, poured)
    return state.replace(data=data, cup_g=state.cup_g - poured, head_cm=h, fall=fall,
                         bowl_g=state.bowl_g + landed)


def _scale_sample(rig: Rig, state: RigState, u) -> RigState:
    """The physics steps of one internal scale period, then the scale samples the bowl."""
    state = lax.fori_loop(0, rig.rig_cfg.substeps_per_sample, lambda _, s: _physics_step(rig, s, u), state,
                          unroll=rig.unroll[0])
    return state.replace(fir=scale.fir_push(state.fir, state.bowl_g))


def step(rig: Rig, state: RigState, u) -> RigState:
    """One control step (1 / rate_hz s) with wrist velocity command u: [1] or scalar (rad/s)."""
    cfg = rig.rig_cfg
    u = jnp.clip(jnp.reshape(u, ()), -cfg.max_velocity, cfg.max_velocity).astype(_dtype(rig))
    n = samples_per_control(cfg, rig.task_cfg)
    with _precision(rig):
        state = lax.fori_loop(0, n, lambda _, s: _scale_sample(rig, s, u), state, unroll=rig.unroll[1])
    k_read, key = jax.random.split(state.key)
    # the readout in float64 (the noise drawn as the float64 rig's: see reset)
    filtered = scale.fir_output(state.fir.astype(jnp.float64), state.window)
    reading = scale.read(filtered, k_read, cfg.scale_noise_g, cfg.scale_quantum_g).astype(state.reading.dtype)
    return state.replace(reading=reading, prev_reading=state.reading, key=key, t=state.t + 1)


def observe(rig: Rig, state: RigState) -> jax.Array:
    """The paper's 4-D state s: [4] (see the module docstring)."""
    target = rig.task_cfg.target_g
    f64 = lambda x: x.astype(jnp.float64)  # (a float32 rig's, as the learner's precision)
    return jnp.stack([
        f64(state.data.qpos[0]),
        target - f64(state.reading),
        f64(state.prev_reading) - f64(state.reading),
        f64(state.fill) - f64(state.reading),
    ])


def ground_truth(state: RigState) -> jax.Array:
    """Grams poured once the stream has landed: bowl + in flight (= fill - cup), float64."""
    return (state.bowl_g + jnp.sum(state.fall)).astype(jnp.float64)


class Rollout(NamedTuple):
    """One rollout. S: [T+1, 4] observations; U: [T, 1] commands (after clipping);
    poured: [T+1] true grams poured (bowl + in flight) at each control step;
    angle: [T+1]; cup_g: [T+1]; error: true grams poured at T minus the target."""

    S: jax.Array
    U: jax.Array
    poured: jax.Array
    angle: jax.Array
    cup_g: jax.Array
    error: jax.Array


# policy(carry, s: [4], t, key) -> (carry, u: [1])
Policy = Callable[[Any, jax.Array, jax.Array, jax.Array], tuple[Any, jax.Array]]


def _per_lane(tree, fill, key):
    """tree with every leaf made to depend on fill and key (+ 0 * fill * key's first word:
    the same values).

    Why: under vmap, a lax.scan finds which of its carries are batched by a fixed point,
    batching its body again each round, and its nested loops (the scale samples, the
    physics substeps, MJX's solver) do the same inside each round. The fields reset leaves
    equal on every lane (mjx.make_data's zeros) become per-lane after one step, so every
    level took extra rounds. Batched from the start, each level batches its body once.
    The zero must be computed from fill: zeros_like(fill), the first form (2026-12-17), is a
    constant under vmap and batched nothing (tests/test_rig.py pins this). Tracing a 4-lane
    rollout under one vmap takes 1.4 s instead of 2.9 s, under two 1.8 s instead of 4.9 s
    (BENCHMARKS.md, "Tracing the rig"). And from the key: under GPS's vmap over seeds the
    fills (the task's conditions) are the same on every seed and only the keys differ, so a
    zero of the fill alone left that level's fixed point its extra rounds (the default GPS
    init traced in 2.1-2.4 s instead of 3.0-3.5 s, its iteration in 3.9-4.8 s instead of
    4.5-5.3 s; the same compiled run time, and make pour's results to the last digit:
    BENCHMARKS.md, "Tracing"). Without vmap it adds a few no-op additions.
    """
    bits = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    zero = 0.0 * jnp.asarray(fill, jnp.float64) * jnp.ravel(bits)[0].astype(jnp.float64)
    lane = lambda x: x if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x + zero.astype(x.dtype)
    return jax.tree.map(lane, tree)


def rollout(rig: Rig, policy: Policy, carry0, fill, key, reset_key=None) -> Rollout:
    """Run `policy` for T control steps from an upright cup holding `fill` grams.

    A single rollout; vmap over (carry0, fill, key) for conditions, and again
    for seeds or samples. key draws the scale's delay window and noise (its first half)
    and the policy's keys; reset_key, when given, draws the rig's part instead (rollouts that
    share it share the delay window: a diagnostic, no rig the learner runs on can do that).
    """
    T = rig.task_cfg.horizon
    k_reset, k_policy = jax.random.split(key)
    if reset_key is not None:
        k_reset = reset_key
    state0, carry0 = _per_lane((reset(rig, fill, k_reset), carry0), fill, key)
    lim = rig.rig_cfg.max_velocity

    def body(c, inp):
        state, carry = c
        t, k = inp
        s = observe(rig, state)
        carry, u = policy(carry, s, t, k)
        u = jnp.clip(jnp.reshape(u, (1,)), -lim, lim)
        new = step(rig, state, u)
        return (new, carry), (s, u, ground_truth(state), s[0], state.cup_g.astype(jnp.float64))

    (final, _), (S, U, poured, angle, cup) = lax.scan(
        body, (state0, carry0), (jnp.arange(T), jax.random.split(k_policy, T)))
    app = lambda xs, x: jnp.concatenate([xs, x[None]])
    return Rollout(
        S=app(S, observe(rig, final)),
        U=U,
        poured=app(poured, ground_truth(final)),
        angle=app(angle, final.data.qpos[0].astype(jnp.float64)),
        cup_g=app(cup, final.cup_g.astype(jnp.float64)),
        error=ground_truth(final) - rig.task_cfg.target_g,
    )


def rollout_conditions(rig: Rig, policy: Policy, carry0, fills, key) -> Rollout:
    """All conditions at once: fills: [N]; carry0 with a leading [N] axis; one key.

    Extra leading axes (seeds, samples): vmap this again.
    """
    keys = jax.random.split(key, fills.shape[0])
    return jax.vmap(lambda c, f, k: rollout(rig, policy, c, f, k))(carry0, fills, keys)
