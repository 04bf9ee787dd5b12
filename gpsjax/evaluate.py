"""Evaluate a controller on the rig's conditions: errors, time to target, a table."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gpsjax.rig.rig import Rig, Rollout, rollout_conditions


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
