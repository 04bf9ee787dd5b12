"""Nominal trajectories and time-varying linear-Gaussian controllers.

The controller is stored in absolute form, ``u ~ N(K_t x + k_t, cov_t)``. The
paper writes the same local policy around the optimized trajectory as
``u = u_hat_t + L_t (x - x_hat_t)``; hence ``L_t = K_t`` and
``k_t = u_hat_t - K_t x_hat_t`` (see :func:`controller_from_trajectory`).
"""

from __future__ import annotations

from flax import struct
import jax
import jax.numpy as jnp

from gpsjax.control import linalg


@struct.dataclass
class Trajectory:
    """A nominal trajectory. X: [T+1, dx] states; U: [T, du] controls."""

    X: jax.Array
    U: jax.Array

    @property
    def T(self) -> int:
        return self.U.shape[-2]


@struct.dataclass
class LinearGaussianController:
    """u_t ~ N(K_t x_t + k_t, cov_t).

    K: [T, du, dx]; k: [T, du]; cov: [T, du, du]; chol_cov: [T, du, du]
    (lower Cholesky factor of cov); inv_cov: [T, du, du].
    """

    K: jax.Array
    k: jax.Array
    cov: jax.Array
    chol_cov: jax.Array
    inv_cov: jax.Array

    @property
    def T(self) -> int:
        return self.K.shape[-3]


def _check_trajectory(trajectory: Trajectory) -> tuple[int, int, int]:
    X, U = trajectory.X, trajectory.U
    if X.ndim != 2 or U.ndim != 2:
        raise ValueError(f"Trajectory wants X: [T+1, dx], U: [T, du]; got X {X.shape}, U {U.shape}")
    if X.shape[0] != U.shape[0] + 1:
        raise ValueError(f"Trajectory X has {X.shape[0]} rows, want T+1 = {U.shape[0] + 1} (U: {U.shape})")
    return U.shape[0], X.shape[1], U.shape[1]


def make_controller(K: jax.Array, k: jax.Array, cov: jax.Array) -> LinearGaussianController:
    """Controller from K: [T, du, dx], k: [T, du], cov: [T, du, du] (symmetric PD)."""
    if K.ndim != 3 or k.shape != K.shape[:2] or cov.shape != (K.shape[0], K.shape[1], K.shape[1]):
        raise ValueError(
            f"make_controller wants K: [T, du, dx], k: [T, du], cov: [T, du, du]; "
            f"got K {K.shape}, k {k.shape}, cov {cov.shape}"
        )
    cov = 0.5 * (cov + jnp.swapaxes(cov, -1, -2))
    chol = linalg.cholesky(cov)
    return LinearGaussianController(K=K, k=k, cov=cov, chol_cov=chol, inv_cov=linalg.inverse_spd(chol))


def controller_from_precision(
    trajectory: Trajectory, K: jax.Array, precision: jax.Array
) -> LinearGaussianController:
    """Controller around a trajectory whose covariance is precision^{-1}.

    With precision = Q_uu (the iLQG choice, as in the GPS codes) the controller is
    the maximum-entropy solution: its noise is large along directions where the
    Q-function is flat, small where deviating is expensive.
    trajectory: X [T+1, dx], U [T, du]; K: [T, du, dx]; precision: [T, du, du] PD.
    """
    T, dx, du = _check_trajectory(trajectory)
    if K.shape != (T, du, dx) or precision.shape != (T, du, du):
        raise ValueError(
            f"controller_from_precision wants K: {(T, du, dx)}, precision: {(T, du, du)}; "
            f"got K {K.shape}, precision {precision.shape}"
        )
    P = 0.5 * (precision + jnp.swapaxes(precision, -1, -2))
    cov = linalg.inverse_spd(linalg.cholesky(P))
    k = trajectory.U - jnp.einsum("tux,tx->tu", K, trajectory.X[:-1])
    return LinearGaussianController(K=K, k=k, cov=cov, chol_cov=linalg.cholesky(cov), inv_cov=P)


def controller_from_trajectory(
    trajectory: Trajectory, K: jax.Array, cov: jax.Array | float = 1.0
) -> LinearGaussianController:
    """The paper's local policy u = U_t + K_t (x - X_t) (+ noise of covariance cov).

    trajectory: X [T+1, dx], U [T, du]; K: [T, du, dx]; cov: [T, du, du], [du, du]
    or a scalar (times the identity).
    """
    T, dx, du = _check_trajectory(trajectory)
    if K.shape != (T, du, dx):
        raise ValueError(f"controller_from_trajectory wants K: {(T, du, dx)}, got {K.shape}")
    cov = jnp.asarray(cov, dtype=trajectory.U.dtype)
    if cov.ndim == 0:
        cov = cov * jnp.eye(du, dtype=cov.dtype)
    cov = jnp.broadcast_to(cov, (T, du, du))
    k = trajectory.U - jnp.einsum("tux,tx->tu", K, trajectory.X[:-1])
    return make_controller(K, k, cov)


def controller_mean(ctrl: LinearGaussianController, x: jax.Array, t) -> jax.Array:
    """Mean action K_t x + k_t. x: [dx]; t: int (may be traced) -> [du]."""
    return ctrl.K[t] @ x + ctrl.k[t]


def controller_action(ctrl: LinearGaussianController, x: jax.Array, t, noise: jax.Array) -> jax.Array:
    """Sampled action K_t x + k_t + chol_cov_t @ noise. x: [dx]; noise: [du] ~ N(0, I) -> [du]."""
    return controller_mean(ctrl, x, t) + ctrl.chol_cov[t] @ noise


def controller_as_policy(ctrl: LinearGaussianController):
    """pi(x: [dx], t) -> [du], the controller's mean; e.g. a trust region for the policy term."""
    return lambda x, t: controller_mean(ctrl, x, t)
