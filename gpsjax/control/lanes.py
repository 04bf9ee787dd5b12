"""Per-lane work that only a few lanes of a vmapped batch need, run on those lanes only.

``only_where(need, fn, args, fallback)`` is, for one lane, ``fn(args) if need else fallback``.
Written with ``lax.cond`` and batched by ``jax.vmap``, that would run ``fn`` on every lane and
select; a ``lax.while_loop`` of retries, batched, runs every lane until the slowest is done. Here
``fn`` runs on the lanes that need it, gathered into rounds of ``ceil(share * N)`` lanes of the
N that all enclosing vmaps batch together (seeds x conditions, however deeply nested), and the
results are scattered back: the same numbers per lane, at the cost of the few.

The case it is for: iLQG's regularization retries (gpsjax.control.ilqg). In a first iteration at
1,024 seeds about 1 % of the 10,240 condition-lanes need more than one backward pass and 0.7 %
fail all twelve, so the batched retry loop ran twelve passes over all of them at every inner
step; on one H100 those passes were a quarter of the iteration (BENCHMARKS.md).

The vmap rule (``jax.custom_batching.custom_vmap``) adds each enclosing vmap's axis in front
and calls the next level, so the rounds see every batched lane at once; without a vmap the lane
runs ``lax.cond``. ``fn`` must not close over traced values (pass them in ``args``), and the
result is not differentiable in reverse mode (custom_vmap's limit).
"""

from __future__ import annotations

import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
from jax import lax


def only_where(need: jax.Array, fn: Callable[[Any], Any], args: Any, fallback: Any, share: float = 1 / 32):
    """fn(args) where need, else fallback (per lane; need: [] bool; fallback has fn's output
    structure, shapes and dtypes). share: the lanes of a vmapped batch handled per round."""
    if not 0 < share <= 1:
        raise ValueError(f"share={share!r}: must be in (0, 1]")
    return _level(fn, share, 0)(need, args, fallback)


def _level(fn, share, depth):
    """only_where for operands with `depth` leading batch axes (the vmaps caught so far)."""

    @jax.custom_batching.custom_vmap
    def run(need, args, fallback):
        if depth == 0:
            return lax.cond(need, fn, lambda _: fallback, args)
        return _rounds(fn, share, need, args, fallback)

    @run.def_vmap
    def rule(axis_size, in_batched, need, args, fallback):
        # this vmap's axis is at 0 on the batched operands; broadcast the rest to it
        lift = lambda b, x: x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x))
        need, args, fallback = (jax.tree.map(lift, b, x) for b, x in zip(in_batched, (need, args, fallback)))
        out = _level(fn, share, depth + 1)(need, args, fallback)
        return out, jax.tree.map(lambda _: True, out)

    return run


def _rounds(fn, share, need, args, fallback):
    """fn on the lanes of `need` ([*B] bool, B the batch axes in front of every operand), at
    most M = ceil(share * N) of the N lanes a round, scattered into fallback."""
    B = need.shape
    N = math.prod(B)
    M = max(1, math.ceil(share * N))
    flat = lambda x: jnp.reshape(x, (N,) + jnp.shape(x)[len(B):])
    args, out = jax.tree.map(flat, args), jax.tree.map(flat, fallback)

    def body(c):
        out, left = c
        idx = jnp.nonzero(left, size=M, fill_value=N)[0]  # N (past the end): no lane
        part = jax.vmap(fn)(jax.tree.map(lambda a: jnp.take(a, idx, axis=0, mode="clip"), args))
        out = jax.tree.map(lambda o, p: o.at[idx].set(p, mode="drop"), out, part)
        return out, left.at[idx].set(False, mode="drop")

    out, _ = lax.while_loop(lambda c: jnp.any(c[1]), body, (out, jnp.reshape(need, (N,))))
    return jax.tree.map(lambda o: jnp.reshape(o, B + o.shape[1:]), out)
