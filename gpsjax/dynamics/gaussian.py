"""Gaussian log-densities and weighted moments: the building blocks of the GMM's EM
(gpsjax.dynamics.gmm) and the NIW posterior fits (gpsjax.dynamics.niw).

Two of them come in two forms that agree to rounding: one for the CPU and a stacked one for
the GPU, where EM at many seeds waits on memory (``_stacked_default``).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular

_LOG_2PI = math.log(2.0 * math.pi)


def _safe_log(w: jax.Array) -> jax.Array:
    """log w with log 0 = -inf and no NaN in either branch."""
    return jnp.where(w > 0, jnp.log(jnp.where(w > 0, w, 1.0)), -jnp.inf)


def _tiny(x: jax.Array) -> jax.Array:
    return jnp.finfo(x.dtype).tiny


def gaussian_log_prob(data: jax.Array, mean: jax.Array, cov: jax.Array) -> jax.Array:
    """log N(data_i | mean, cov) by Cholesky. data: [N, D], mean: [D], cov: [D, D] -> [N]."""
    D = data.shape[-1]
    L = jnp.linalg.cholesky(cov)
    # A matmul by the small inverse factor is about twice as fast on CPU as a
    # triangular solve with N right-hand sides, and as accurate at these sizes.
    L_inv = solve_triangular(L, jnp.eye(D, dtype=cov.dtype), lower=True)
    y = (data - mean) @ L_inv.T
    return -0.5 * jnp.sum(y * y, axis=1) - jnp.sum(jnp.log(jnp.diagonal(L))) - 0.5 * D * _LOG_2PI


def _stacked_default() -> bool:
    """component_log_probs' and second_moments' form where none is asked for: stacked off the CPU."""
    return jax.default_backend() != "cpu"


def second_moments(r: jax.Array, z: jax.Array, *, stacked: bool | None = None) -> jax.Array:
    """sum_n r[n, k] z[n, d] z[n, e]. r: [N, K], z: [N, D] -> [K, D, D].

    stacked: the [N, K D] weighted rows, transposed, times z (one GEMM: 19 ms against the
    einsum's 24 ms at 10,240 mixtures on an H100, benchmarks/dynamics_em_gpu.md); False: the einsum
    (the CPU's: faster there); None: by the default backend. They agree to rounding."""
    if stacked is None:
        stacked = _stacked_default()
    if not stacked:
        return jnp.einsum("nk,nd,ne->kde", r, z, z)
    (N, K), D = r.shape, z.shape[1]
    return ((r[:, :, None] * z[:, None, :]).reshape(N, K * D).T @ z).reshape(K, D, D)


def component_log_probs(data: jax.Array, means: jax.Array, covs: jax.Array, *,
                        stacked: bool | None = None) -> jax.Array:
    """log N(data_i | means_k, covs_k). data: [N, D], means: [K, D], covs: [K, D, D] -> [N, K].

    stacked: whiten the data against all K inverse factors in one matmul, [N, D] @ [D, K D],
    and shift by each mean's whitened image after (the GPU's choice: its per-component form
    writes the [K, N, D] differences and their products, and memory is what EM waits on at
    many seeds); False: one small matmul of the differences per component (the CPU's);
    None: by the default backend. Both agree to rounding (tests/test_gmm.py)."""
    if stacked is None:
        stacked = _stacked_default()
    if not stacked:
        return jax.vmap(gaussian_log_prob, in_axes=(None, 0, 0), out_axes=1)(data, means, covs)
    K, D = means.shape
    L = jnp.linalg.cholesky(covs)
    eye = jnp.broadcast_to(jnp.eye(D, dtype=covs.dtype), covs.shape)
    A = jnp.swapaxes(solve_triangular(L, eye, lower=True), 1, 2)  # [K, D, D]: y_k = x @ A_k
    y = jnp.einsum("nd,kde->nke", data, A) - jnp.einsum("kd,kde->ke", means, A)[None]
    log_det = jnp.sum(jnp.log(jnp.diagonal(L, axis1=1, axis2=2)), axis=1)
    return -0.5 * jnp.sum(y * y, axis=2) - log_det[None] - 0.5 * D * _LOG_2PI


def weighted_mean_cov(data: jax.Array, weights: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Weighted mean and maximum-likelihood (divide by sum w) covariance.

    data: [N, D] (masked rows already finite), weights: [N] -> mean: [D], cov: [D, D].
    """
    W = jnp.maximum(jnp.sum(weights), _tiny(data))
    mean = weights @ data / W
    diff = data - mean
    cov = (weights[:, None] * diff).T @ diff / W
    return mean, 0.5 * (cov + cov.T)
