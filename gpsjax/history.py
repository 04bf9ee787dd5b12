"""The state augmented with its history: x_t = [s_t, s_{t-1}, ..., s_{t-n+1}].

The scale's reading lags the water by up to a second, so one 4-D state does not
tell the learner what is already on its way; the previous n - 1 states do
(the paper's section 3.1). Newest first, so x[:4] is always the current state.

Padding: before n - 1 steps have passed, the missing previous states are
copies of s_0 (the rig starts at rest, so "nothing has happened yet" is
exactly what the copies say).
"""

from __future__ import annotations

import jax.numpy as jnp


def init_history(s0, n: int):
    """A history buffer [n, ds] filled with s0: [ds]."""
    if n < 1:
        raise ValueError(f"history n={n!r}: must be >= 1")
    return jnp.tile(s0[None], (n, 1))


def push(hist, s):
    """Shift in the newest state. hist: [n, ds], s: [ds] -> [n, ds] (newest first)."""
    return jnp.concatenate([s[None], hist[:-1]], axis=0)


def flatten(hist):
    """[n, ds] -> x: [n * ds] (newest first)."""
    return jnp.reshape(hist, (-1,))


def augment(S, n: int):
    """Augment a whole sequence. S: [T+1, ds] -> X: [T+1, n * ds]; X[t] = [S_t, ..., S_{t-n+1}]
    with S_j = S_0 for j < 0."""
    if n < 1:
        raise ValueError(f"history n={n!r}: must be >= 1")
    idx = jnp.maximum(jnp.arange(S.shape[0])[:, None] - jnp.arange(n)[None, :], 0)  # [T+1, n]
    return jnp.reshape(S[idx], (S.shape[0], -1))
