"""Transition points and history blocks: the data layout of the dynamics fit (gpsjax.dynamics.niw).

- :func:`transition_points` (and :func:`transition_points_all` over conditions): the rows
  ``z = [x_t, u_t, x_{t+1}]`` the mixture and the per-timestep NIW fits are over;
- :func:`expand_history`: the dynamics of a history-stacked state from those of its
  newest block (the older blocks shift exactly);
- ``_gmm_points``: all transition points as weighted rows for the mixture.

Moved out of niw.py unchanged; niw re-exports every name, so ``from gpsjax.dynamics.niw
import transition_points`` keeps working.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def transition_points(X: jax.Array, U: jax.Array, block: int | None = None) -> jax.Array:
    """Z[j, t] = [x_t, u_t, x_{t+1}] of rollout j. X: [M, T+1, dx], U: [M, T, du] -> [M, T, 2dx+du].

    block: for a history-stacked state (see :func:`expand_history`) only the newest block
    x_{t+1}[:block] is a transition to fit -> [M, T, dx+du+block]."""
    nxt = X[:, 1:] if block is None else X[:, 1:, :block]
    return jnp.concatenate([X[:, :-1], U, nxt], axis=-1)


def expand_history(F: jax.Array, f: jax.Array, S: jax.Array, dx: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The dynamics of a history-stacked state x = [s_t, s_{t-1}, ...] (newest first, blocks
    of k) from those of its newest block: x_{t+1}[:k] ~ N(F [x; u] + f, S) and the older
    blocks shift exactly, x_{t+1}[k:] = x_t[:dx-k] (no noise).

    F: [T, k, dx+du], f: [T, k], S: [T, k, k] -> F: [T, dx, dx+du], f: [T, dx], Sigma: [T, dx, dx].
    """
    T, k, dxu = F.shape
    shift = jnp.broadcast_to(jnp.eye(dx - k, dxu, dtype=F.dtype), (T, dx - k, dxu))
    F = jnp.concatenate([F, shift], axis=1)
    f = jnp.concatenate([f, jnp.zeros((T, dx - k), f.dtype)], axis=1)
    Sigma = jnp.zeros((T, dx, dx), S.dtype).at[:, :k, :k].set(S)
    return F, f, Sigma


def _gmm_points(Z: jax.Array, w: jax.Array) -> tuple[jax.Array, jax.Array]:
    """All transition points as rows. Z: [..., M, T, D], w: [..., M] -> [P, D], [P]."""
    T, D = Z.shape[-2:]
    return Z.reshape(-1, D), jnp.broadcast_to(w[..., None], Z.shape[:-1]).reshape(-1)


def transition_points_all(X: jax.Array, U: jax.Array, block: int | None = None) -> jax.Array:
    """transition_points over a leading condition axis. X: [N, M, T+1, dx] -> [N, M, T, D]."""
    return jax.vmap(lambda X, U: transition_points(X, U, block))(X, U)
