"""Cholesky factor and solve of small SPD matrices, with the 1 x 1 case in closed form.

The controls of the pouring task are one-dimensional (du = 1), so the backward pass and the
controllers factor 1 x 1 matrices, a batch of them per timestep and condition. jnp.linalg
and jax.scipy.linalg call LAPACK (potrf, trsm) on the CPU, cuSOLVER on the GPU, once per
batch; at 1 x 1 such a call costs far more than the square root and two divisions it
computes (the inner loop of one GPS iteration: benchmarks/notes). For n = 1 these functions
compute the same numbers elementwise, with LAPACK's failure kept: a matrix that is not
positive definite gets a NaN factor, as jnp.linalg.cholesky gives. n > 1: the library's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def cholesky(A: jax.Array) -> jax.Array:
    """A: [..., n, n] symmetric -> its lower Cholesky factor L: [..., n, n] (NaN where A is
    not positive definite, as jnp.linalg.cholesky)."""
    if A.shape[-1] != 1:
        return jnp.linalg.cholesky(A)
    return jnp.where(A > 0, jnp.sqrt(jnp.where(A > 0, A, 1.0)), jnp.nan)


def cho_solve(L: jax.Array, B: jax.Array) -> jax.Array:
    """L: [n, n] lower factor of A, B: [n, k] or [n] -> A^-1 B (as jax.scipy.linalg.cho_solve
    with lower=True: two triangular solves, here two divisions for n = 1)."""
    if L.shape[-1] != 1:
        return jax.scipy.linalg.cho_solve((L, True), B)
    l = L[0, 0]
    return (B / l) / l


def inverse_spd(L: jax.Array) -> jax.Array:
    """L: [..., n, n] lower factors of SPD A -> A^-1: [..., n, n], symmetrized."""
    eye = jnp.broadcast_to(jnp.eye(L.shape[-1], dtype=L.dtype), L.shape)
    inv = jax.vmap(cho_solve)(L.reshape(-1, *L.shape[-2:]), eye.reshape(-1, *L.shape[-2:])).reshape(L.shape)
    return 0.5 * (inv + jnp.swapaxes(inv, -1, -2))
