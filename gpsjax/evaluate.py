"""Evaluate controllers on the rig: errors, time to target, tables; several controllers
on the same fills and the same delay draws in one program (experiments/evaluate.py)."""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from gpsjax.tasks.pouring import baseline_controllers  # noqa: F401  (re-exported)
from gpsjax.rig.rig import Rig, Rollout, rollout, rollout_conditions


def broadcast_carry(carry, n: int):
    """Give every leaf of a policy's initial carry a leading [n] axis."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), carry)


def run_controller(rig: Rig, ctrl, fills, key) -> Rollout:
    """Roll a baseline controller (`init()` + policy call) out on fills: [N], jitted."""
    fills = jnp.asarray(fills, jnp.float64)
    carry0 = broadcast_carry(ctrl.init(), fills.shape[0])
    return jax.jit(lambda k: rollout_conditions(rig, ctrl, carry0, fills, k))(key)


def time_to_target(poured, target: float, dt: float, tol: float = 10.0):
    """Seconds until the true grams poured first come within `tol` of the target
    (poured >= target - tol); NaN if never. poured: [..., T+1] -> [...]"""
    poured = np.asarray(poured)
    hit = poured >= target - tol
    t = np.argmax(hit, axis=-1).astype(float) * dt
    return np.where(hit.any(axis=-1), t, np.nan)


def error_table(name: str, fills, errors, times) -> str:
    """condition | fill (g) | error (g, poured - target) | time to within 10 g (s), + mean/max."""
    errors = np.asarray(errors)
    lines = [f"## {name}", "", "| condition | fill (g) | error (g) | time to within 10 g of the target (s) |",
             "|---:|---:|---:|---:|"]
    for i, (f, e, t) in enumerate(zip(np.asarray(fills), errors, times)):
        ts = "never" if np.isnan(t) else f"{t:.1f}"
        lines.append(f"| {i} | {f:.1f} | {e:+.1f} | {ts} |")
    a = np.abs(errors)
    lines.append(f"| **mean / max abs** | | **{a.mean():.1f} / {a.max():.1f}** | |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- several controllers, many draws


def draw_keys(seed: int, draws: int, n_fills: int) -> jax.Array:
    """Rig keys [draws, n_fills, 2]: draw d splits PRNGKey(seed + d) over the fills, as
    :func:`run_controller` and `rollout_conditions` split their key, so draw 0 is
    ``run_controller(rig, ctrl, fills, PRNGKey(seed))`` (experiments/baselines.py).

    A rollout's key draws its scale delay (the FIR window) and noise: every controller
    rolled out with the same keys meets the same delays.
    """
    if isinstance(draws, bool) or not isinstance(draws, (int, np.integer)) or draws < 1:
        raise ValueError(f"draws={draws!r}: must be an integer >= 1")
    return jnp.stack([jax.random.split(jax.random.PRNGKey(seed + d), n_fills) for d in range(draws)])


def select_policy(ctrls: Sequence, index):
    """One rig policy running ctrls[index] (index may be traced, e.g. vmapped).

    The carry is the tuple of every controller's carry, and every controller is
    stepped (all but the selected one's commands are dropped), so one trace of the
    rig serves all of them. ctrls: objects with init() and
    __call__(carry, s, t, key) -> (carry, u: [du]) (the baselines, gpsjax.trained).
    """
    def init():
        return tuple(c.init() for c in ctrls)

    def policy(carry, s, t, key):
        outs = [c(ci, s, t, key) for c, ci in zip(ctrls, carry)]
        return tuple(o[0] for o in outs), jnp.stack([o[1] for o in outs])[index]

    return init, policy


def rollout_controllers(rig: Rig, ctrls: Sequence, fills, keys) -> Rollout:
    """Every controller on every (draw, fill), in one jitted program.

    fills: [N] grams; keys: [D, N, 2] (:func:`draw_keys`; controller c's rollout
    (d, i) uses keys[d, i], the same for every c) -> Rollout with leading axes
    [C, D, N] (C = len(ctrls)). The program is traced once per process for a rig and the
    controllers' kinds (:func:`_program`): a second call with other weights, keys or fills
    of the same shapes runs it again.
    """
    fills = jnp.asarray(fills, jnp.float64)
    keys = jnp.asarray(keys)
    if keys.ndim != 3 or keys.shape[1] != fills.shape[0]:
        raise ValueError(f"keys must be [D, N={fills.shape[0]}, 2], got {keys.shape}")
    # the controllers' arrays (a trained policy's weights) go in as arguments, the rest
    # (frozen configs such as the baselines) as constants: the compiled program depends
    # on the controllers' kinds and shapes only, not on their weights
    ctrls = tuple(ctrls)
    leaves, treedef = jax.tree.flatten(ctrls)
    is_array = [isinstance(leaf, (jax.Array, np.ndarray)) for leaf in leaves]
    arrays = [leaf for leaf, a in zip(leaves, is_array) if a]
    statics = tuple(None if a else leaf for leaf, a in zip(leaves, is_array))
    program = _program((_rig_key(rig), repr(treedef), statics),
                       lambda: _controllers_program(rig, treedef, leaves, is_array))
    return program(arrays, jnp.arange(len(ctrls)), fills, keys)


def _controllers_program(rig: Rig, treedef, leaves, is_array):
    """rollout_controllers' program, unjitted: (arrays, index [C], fills [N], keys [D, N, 2])
    -> Rollout [C, D, N]."""
    def run(arrays, index, fills, keys):
        it = iter(arrays)
        cs = jax.tree.unflatten(treedef, [next(it) if a else leaf for leaf, a in zip(leaves, is_array)])

        def one(c, fill, key):
            init, policy = select_policy(cs, c)
            return rollout(rig, policy, init(), fill, key)

        # one vmap over the C D N lanes (the rig's loops batched once; under three nested
        # vmaps each level batched them again: twice the trace)
        C, (D, N) = index.shape[0], keys.shape[:2]
        lanes = (jnp.repeat(index, D * N), jnp.tile(fills, C * D), jnp.tile(keys.reshape(D * N, -1), (C, 1)))
        out = jax.vmap(one)(*lanes)  # [C D N, ...]
        return jax.tree.map(lambda a: a.reshape((C, D, N) + a.shape[1:]), out)

    return run


# This process's jitted evaluation programs, the newest last. A new jax.jit of a closure traces
# the rig again (5-10 s on the 2-core CPU) even where its compiled program is in the persistent
# cache; jax.jit's own cache cannot hold them, as a Rig (its MJX model) is no hashable static.
_PROGRAMS: OrderedDict = OrderedDict()
MAX_PROGRAMS = 8


def _rig_key(rig: Rig) -> tuple:
    """What a rig's programs depend on: its configs, its unroll and a digest of its model's
    arrays (so a rig whose model was changed after make_rig is another rig)."""
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(rig.model):
        a = np.asarray(leaf)
        digest.update(f"{a.dtype}{a.shape}".encode())
        digest.update(a.tobytes())
    return rig.rig_cfg, rig.task_cfg, rig.unroll, digest.hexdigest()


def _program(key: tuple, make):
    """jax.jit(make()), kept under key (at most MAX_PROGRAMS; a key with an unhashable part,
    such as a controller with a list field, is not kept)."""
    try:
        hash(key)
    except TypeError:
        return jax.jit(make())
    if key in _PROGRAMS:
        _PROGRAMS.move_to_end(key)
    else:
        _PROGRAMS[key] = jax.jit(make())
        while len(_PROGRAMS) > MAX_PROGRAMS:
            _PROGRAMS.popitem(last=False)
    return _PROGRAMS[key]


def error_stats(errors, tolerance: float = 10.0) -> dict:
    """Summary of signed errors (g, any shape): mean |e|, its 90th percentile, max |e|, the
    fraction with |e| <= tolerance, and the mean signed error."""
    a = np.abs(np.asarray(errors, np.float64))
    return {"mean_abs_error_g": float(a.mean()), "p90_abs_error_g": float(np.percentile(a, 90)),
            "max_abs_error_g": float(a.max()), "within_tolerance": float(np.mean(a <= tolerance)),
            "mean_error_g": float(np.mean(errors))}


def comparison_table(errors: dict, tolerance: float = 10.0) -> str:
    """A markdown table, one row per controller. errors: {name: signed errors (g), any shape}."""
    lines = [f"| controller | mean abs error (g) | 90th percentile (g) | max abs error (g) | "
             f"within ±{tolerance:g} g |", "|---|---:|---:|---:|---:|"]
    for name, e in errors.items():
        s = error_stats(e, tolerance)
        lines.append(f"| {name} | {s['mean_abs_error_g']:.1f} | {s['p90_abs_error_g']:.1f} | "
                     f"{s['max_abs_error_g']:.1f} | {100 * s['within_tolerance']:.0f} % |")
    return "\n".join(lines)


def compare_controllers(rig: Rig, ctrls: dict, fills, draws: int, seed: int = 0,
                        tolerance: float = 10.0) -> tuple[dict, Rollout]:
    """Every controller of ctrls ({name: controller}) on fills: [N] under the same `draws`
    delay draws (:func:`draw_keys` (seed, draws)) -> (summary, rollouts [C, D, N, ...]).

    summary: {"fills_g": [N], "draws", "key_seed", "tolerance_g", "controllers": {name:
    {"errors_g": [D][N], **error_stats, "per_fill": [N] of {"fill_g", **error_stats}}}}.
    """
    fills = np.asarray(fills, np.float64).reshape(-1)
    r = rollout_controllers(rig, list(ctrls.values()), fills, draw_keys(seed, draws, len(fills)))
    errors = np.asarray(r.error, np.float64)  # [C, D, N]
    out = {}
    for (name, _), e in zip(ctrls.items(), errors):
        out[name] = {"errors_g": e.tolist(), **error_stats(e, tolerance),
                     "per_fill": [{"fill_g": float(f), **error_stats(e[:, i], tolerance)}
                                  for i, f in enumerate(fills)]}
    return {"fills_g": fills.tolist(), "draws": int(draws), "key_seed": int(seed),
            "tolerance_g": float(tolerance), "controllers": out}, r


FLOWING_G_PER_S = 0.5  # a step pours when its true flow exceeds this


def bias_spread(error) -> dict:
    """error: [D, N] final errors (g) over D delay draws of N fills -> {mean_abs_error_g;
    bias_rms_g: rms over fills of the mean error over the draws; spread_rms_g: rms over fills
    of the sd over the draws}: what an error is made of, the policy's bias or the delay's
    spread."""
    error = np.asarray(error, float)
    return {"mean_abs_error_g": float(np.abs(error).mean()),
            "bias_rms_g": float(np.sqrt((error.mean(0) ** 2).mean())),
            "spread_rms_g": float(np.sqrt((error.std(0) ** 2).mean()))}


def flow_stats(poured, error, dt: float, end_steps: int = 4) -> dict:
    """poured: [D, N, T+1] true grams poured at each control step; error: [D, N] final
    errors (g) -> {mean_abs_error_g, bias_rms_g, spread_rms_g (bias_spread); peak_flow_g_per_s;
    end_flow_g_per_s; stop_step, stop_step_sd_over_draws} (experiments/flow_rate.py). The
    stop step of a rollout is the last step whose flow exceeds FLOWING_G_PER_S (0 when it
    never pours); its end flow the mean over the `end_steps` steps up to it (clipped at
    step 0)."""
    poured, error = np.asarray(poured, float), np.asarray(error, float)
    rate = np.diff(poured, axis=-1) / dt  # [D, N, T]
    flowing = rate > FLOWING_G_PER_S
    T = rate.shape[-1]
    stop = np.where(flowing.any(-1), T - 1 - np.argmax(flowing[..., ::-1], -1), 0)  # [D, N]
    idx = np.clip(stop[..., None] - np.arange(end_steps), 0, T - 1)
    end = np.take_along_axis(rate, idx, -1).mean(-1)
    return {**bias_spread(error),
            "peak_flow_g_per_s": float(rate.max(-1).mean()),
            "end_flow_g_per_s": float(end.mean()),
            "stop_step": float(stop.mean()), "stop_step_sd_over_draws": float(stop.std(0).mean())}


def flow_rows(rig: Rig, ctrls: dict, fills, draws: int, seed: int, dt: float, end_steps: int = 4) -> dict:
    """Every controller of ctrls ({name: controller}) on fills: [N] under the same `draws`
    delay draws (:func:`draw_keys` (seed, draws)) -> {name: flow_stats row}."""
    fills = np.asarray(fills, np.float64).reshape(-1)
    r = rollout_controllers(rig, list(ctrls.values()), fills, draw_keys(seed, draws, len(fills)))
    poured, error = np.asarray(r.poured), np.asarray(r.error)
    return {name: flow_stats(poured[c], error[c], dt, end_steps) for c, name in enumerate(ctrls)}


def flow_markdown(rows: dict) -> str:
    """{controller name: flow_stats row} -> a markdown table, a row per controller."""
    lines = ["| controller | mean \\|e\\| (g) | bias rms (g) | spread over draws rms (g) | peak flow (g/s) | "
             "flow before the stop (g/s) | stop step |", "|---|---:|---:|---:|---:|---:|---:|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['mean_abs_error_g']:.2f} | {r['bias_rms_g']:.2f} | {r['spread_rms_g']:.2f} | "
                     f"{r['peak_flow_g_per_s']:.1f} | {r['end_flow_g_per_s']:.1f} | "
                     f"{r['stop_step']:.1f} ± {r['stop_step_sd_over_draws']:.1f} |")
    return "\n".join(lines)
