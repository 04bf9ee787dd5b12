"""Learned time-varying linear-Gaussian dynamics: per-timestep NIW posteriors with a GMM prior.

The paper's §3.3 (after Levine et al.): at each timestep t a Gaussian over the
transition points ``z = [x_t, u_t, x_{t+1}]`` of the condition's M rollouts, with
a normal-inverse-Wishart prior ``(mu0, Phi, m, n0)`` taken from a Gaussian
mixture fitted over all of the condition's points (all t, all rollouts), then
conditioned on ``[x, u]`` to give ``x_{t+1} ~ N(F_t [x_t; u_t] + f_t, Sigma_t)``.

Choices:

- **Posterior** (the paper's formulas, with its typo ``Mm/(n+m)`` read as
  ``Mm/(M+m)``), with W = sum of the rollout weights at t:
  ``mu_t = (m mu0 + W mu_hat) / (m + W)`` and
  ``S_t = (Phi + W Sigma_hat + W m / (W + m) (mu_hat - mu0)(mu_hat - mu0)^T) / (W + n0)``,
  with ``Sigma_hat`` the maximum-likelihood (divide by W) covariance. Then the
  ridge ``sigma_ridge * s_d**2`` is added on the diagonal, s_d the weighted
  standard deviation of dimension d over the condition's points: a ridge of
  ``sigma_ridge`` in standardized units, meaningful for grams and radians alike.
- **Prior per timestep**, ``prior_weighting="paper"`` (default): component i is
  weighted by the joint likelihood of that timestep's samples,
  ``log w_i = sum_j log N(z_j | mu_i, Sigma_i)`` (no mixing weight, as in the
  paper's formula), normalized by log-sum-exp over the active components;
  ``mu0 = sum_i w_i mu_i`` and ``Phi = n0 sum_i w_i Sigma_i`` (the paper's
  ``Phi = n0 Sigma_bar``; it reads ``Phi = sum_i w_i Sigma_i`` with n0 = 1).
  ``prior_weighting="responsibility"`` is the cbfinn/gps variant: w_i is the
  mean over the timestep's samples of the posterior responsibility (mixing
  weights included) and Phi also carries the spread of the component means,
  ``n0 sum_i w_i (Sigma_i + (mu_i - mu0)(mu_i - mu0)^T)``.
- **m = n0 = 1** by default, as the paper.
- **How many components**: K = 8, but only ``floor(points / 40)`` of them
  (at least 1) while data are scarce (``min_samples_per_component``), since a
  full 33-D covariance needs more than 33 points. One rollout of T = 50 thus
  gets one Gaussian over all its points, the paper's §3.3.1 global prior; ten
  rollouts get all 8 components. The count is traced, so one compiled program
  serves the growing buffer.
- **Shared mixture** (``shared_prior=True``): one mixture over every
  condition's valid points; each condition still weights its components by its
  own samples and gets its own ridge scale.
- **Initial state**: ``x0_mean`` the weighted mean of the rollouts' x_0,
  ``x0_cov`` their maximum-likelihood covariance plus the same relative ridge;
  with one rollout it is the ridge alone.
- **Rollout weights** (``mask``) are 0/1 or non-negative frequency weights; a
  masked rollout has no influence, whatever it holds. At least one must be
  positive (with none the fit returns the prior's conditional, finite, but
  from a mixture fitted to nothing). A negative weight is refused (ValueError)
  when the mask is concrete; under jit it counts as 0 and sets the status.
- **Status** (``LinearGaussianDynamics.status``, [] int32 per condition, like
  iLQG's): :data:`STATUS_OK`; :data:`STATUS_NEGATIVE_WEIGHTS` (some weights were
  negative and taken as 0); :data:`STATUS_NONFINITE_DATA` (a rollout with positive
  weight holds a NaN or an infinity); :data:`STATUS_NONFINITE` (F, f, Sigma, x0_mean
  or x0_cov is not finite). The worst one found is reported.
- **Keys**: ``fit_dynamics`` splits its key into one for subsampling and one
  for EM; ``fit_dynamics_all`` gives condition i the i-th of
  ``jax.random.split(key, N)`` (or, with ``shared_prior``, the whole key to the
  one mixture).
"""

from __future__ import annotations

import dataclasses

from flax import struct
import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_factor, cho_solve
from jax.scipy.special import logsumexp

from gpsjax.config import check_bools, check_choice, check_ints, check_numbers, check_optional_ints
from gpsjax.dynamics.gaussian import _safe_log, component_log_probs, weighted_mean_cov
from gpsjax.dynamics.gmm import GMM, fit_gmm, weighted_standardizer
from gpsjax.dynamics.linear_gaussian import LinearGaussianDynamics
from gpsjax.dynamics.transitions import (  # moved there; re-exported, so niw.transition_points etc. still work
    _gmm_points,
    expand_history,
    transition_points,
    transition_points_all,
)

PRIOR_WEIGHTINGS = ("paper", "responsibility")
MEANS = ("posterior", "empirical")

STATUS_OK = 0  # finite data, finite fit
STATUS_NEGATIVE_WEIGHTS = 1  # negative rollout weights, taken as 0
STATUS_NONFINITE_DATA = 2  # a weighted rollout holds NaN or inf
STATUS_NONFINITE = 3  # the fit (F, f, Sigma, x0_mean, x0_cov) is not finite


@dataclasses.dataclass(frozen=True)
class DynamicsConfig:
    """Hyperparameters of the dynamics fit (static: hashable, one compile per value).

    num_components: mixture components K. em_iters: EM iterations at most (compiled in).
    em_tol: EM stops once an iteration raises the mean log-likelihood per point by less
    (0: always em_iters). em_iters_warm: the cap when EM starts from a given mixture
    (GPS starts each iteration's EM from the last one, GPSConfig.warm_start_prior): EM
    then continues over GPS iterations, and a few per iteration follow the data.
    gmm_ridge, sigma_ridge: covariance ridges of the mixture and of the NIW posterior,
    both relative to each dimension's variance. m, n0: prior strengths (paper: 1, 1).
    shared_prior: one mixture over all conditions' points instead of one per condition.
    prior_weighting: "paper" or "responsibility" (see the module docstring).
    min_samples_per_component: use only floor(points / this) components (at least 1), so
    a handful of rollouts gets one global Gaussian prior; 0 = always all K.
    components_from: > 0: count the components from 1 at this many points instead, one
    more every min_samples_per_component points beyond (gpsjax.dynamics.gmm); set to the
    first fit's points (initial rollouts x T) it gives that fit one Gaussian. 0 = off.
    max_gmm_points: fit the mixture on a random subset of at most this many valid points
    (None = all). kmeans_iters: Lloyd iterations of the EM initialization.
    mean: the Gaussian's mean that F, f are conditioned from: "posterior" (the paper's,
    shrunk toward the prior's mu0 by m / (m + W)) or "empirical" (cbfinn/gps: the samples'
    weighted mean; the prior still shapes the covariance, so F). With "empirical" the model
    passes through the samples' mean at every t: its forecast of their mean trajectory
    carries no bias from the prior.
    """

    num_components: int = 8
    em_iters: int = 50
    em_tol: float = 1e-3
    em_iters_warm: int = 10
    gmm_ridge: float = 1e-6
    sigma_ridge: float = 1e-6
    m: float = 1.0
    n0: float = 1.0
    shared_prior: bool = False
    prior_weighting: str = "paper"
    min_samples_per_component: float = 40.0
    components_from: float = 0.0
    max_gmm_points: int | None = None
    kmeans_iters: int = 10
    mean: str = "posterior"

    def __post_init__(self):
        check_ints(self, ("num_components", "em_iters", "em_iters_warm"))
        check_ints(self, ("kmeans_iters",), lo=0)
        check_numbers(self, ("gmm_ridge", "sigma_ridge", "m", "n0"))
        check_numbers(self, ("min_samples_per_component", "em_tol", "components_from"), positive=False)
        check_bools(self, ("shared_prior",))
        check_choice(self, "prior_weighting", PRIOR_WEIGHTINGS)
        check_choice(self, "mean", MEANS)
        check_optional_ints(self, ("max_gmm_points",))


@struct.dataclass
class NIWPrior:
    """Normal-inverse-Wishart prior of one timestep: mu0: [D]; Phi: [D, D]; m: []; n0: []."""

    mu0: jax.Array
    Phi: jax.Array
    m: jax.Array
    n0: jax.Array


def prior_log_weights(gmm: GMM, Zt: jax.Array, w: jax.Array, config: DynamicsConfig) -> jax.Array:
    """Normalized log weight of each component for one timestep's samples.

    Zt: [M, D] samples at t; w: [M] rollout weights -> [K] (-inf for switched-off components).
    """
    return _log_weights(component_log_probs(Zt, gmm.means, gmm.covs), w, gmm.weights, config)


def _log_weights(logN: jax.Array, w: jax.Array, pi: jax.Array, config: DynamicsConfig) -> jax.Array:
    """prior_log_weights from logN: [M, K] = log N(z_j | mu_k, Sigma_k); w: [M]; pi: [K] -> [K]."""
    log_pi = _safe_log(pi)
    if config.prior_weighting == "paper":
        lw = w @ logN
    else:
        logp = logN + log_pi[None]
        log_r = logp - logsumexp(logp, axis=1, keepdims=True)
        lw = logsumexp(log_r + _safe_log(w)[:, None], axis=0)
        # No samples: fall back on the mixing weights rather than 0/0.
        lw = jnp.where(jnp.sum(w) > 0, lw, log_pi)
    lw = jnp.where(pi > 0, lw, -jnp.inf)
    return lw - logsumexp(lw)


def timestep_prior(gmm: GMM, Zt: jax.Array, w: jax.Array, config: DynamicsConfig) -> NIWPrior:
    """(mu0, Phi, m, n0) for one timestep from the mixture. Zt: [M, D]; w: [M]."""
    return _prior_from_log_weights(gmm, prior_log_weights(gmm, Zt, w, config), config)


def _prior_from_log_weights(gmm: GMM, lw: jax.Array, config: DynamicsConfig) -> NIWPrior:
    wk = jnp.exp(lw)
    mu0 = wk @ gmm.means
    Sigma = jnp.einsum("k,kde->de", wk, gmm.covs)
    if config.prior_weighting == "responsibility":
        d = gmm.means - mu0
        Sigma = Sigma + jnp.einsum("k,kd,ke->de", wk, d, d)
    dtype = mu0.dtype
    n0 = jnp.asarray(config.n0, dtype)
    return NIWPrior(mu0=mu0, Phi=n0 * 0.5 * (Sigma + Sigma.T), m=jnp.asarray(config.m, dtype), n0=n0)


def niw_posterior(Zt: jax.Array, w: jax.Array, prior: NIWPrior, ridge: jax.Array,
                  empirical_mean: bool = False) -> tuple[jax.Array, jax.Array]:
    """Posterior mean and covariance of one timestep's Gaussian.

    Zt: [M, D] (masked rows finite), w: [M], ridge: [D] added to the diagonal -> mu: [D], Sigma: [D, D].
    empirical_mean: mu is the samples' weighted mean instead (DynamicsConfig.mean).
    """
    W = jnp.sum(w)
    mu_hat, Sigma_hat = weighted_mean_cov(Zt, w)
    d = mu_hat - prior.mu0
    mu = mu_hat if empirical_mean else (prior.m * prior.mu0 + W * mu_hat) / (prior.m + W)
    Sigma = (prior.Phi + W * Sigma_hat + (W * prior.m / (W + prior.m)) * jnp.outer(d, d)) / (W + prior.n0)
    Sigma = 0.5 * (Sigma + Sigma.T) + jnp.diag(ridge)
    return mu, Sigma


def condition_on_xu(mu: jax.Array, Sigma: jax.Array, dxu: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Condition N(mu, Sigma) over [xu, x'] on its first dxu entries.

    mu: [D], Sigma: [D, D] -> F: [D-dxu, dxu], f: [D-dxu], S: [D-dxu, D-dxu] with
    x' | xu ~ N(F xu + f, S).
    """
    Sxx = Sigma[:dxu, :dxu]
    Syx = Sigma[dxu:, :dxu]
    F = cho_solve(cho_factor(Sxx, lower=True), Syx.T).T
    f = mu[dxu:] - F @ mu[:dxu]
    S = Sigma[dxu:, dxu:] - F @ Syx.T
    return F, f, 0.5 * (S + S.T)


def _check_condition(X, U, mask, *, batch: bool):
    lead = "[N, M, " if batch else "[M, "
    nd = 4 if batch else 3
    X, U, mask = jnp.asarray(X), jnp.asarray(U), jnp.asarray(mask)
    if X.ndim != nd:
        raise ValueError(f"X must have shape {lead}T+1, dx], got shape {X.shape}")
    if U.ndim != nd:
        raise ValueError(f"U must have shape {lead}T, du], got shape {U.shape}")
    if X.shape[:-3] != U.shape[:-3] or X.shape[-3] != U.shape[-3]:
        raise ValueError(f"X {X.shape} and U {U.shape} disagree on the leading {lead[:-2]}] axes")
    if X.shape[-2] != U.shape[-2] + 1 or U.shape[-2] < 1:
        raise ValueError(f"X must have T+1 = {U.shape[-2] + 1} >= 2 steps to U's T = {U.shape[-2]}, got X {X.shape}")
    if X.shape[-1] < 1 or U.shape[-1] < 1:
        raise ValueError(f"dx and du must be >= 1, got X {X.shape}, U {U.shape}")
    if mask.shape != X.shape[:-2]:
        raise ValueError(f"mask must have shape {X.shape[:-2]} (one entry per rollout), got {mask.shape}")
    if not isinstance(mask, jax.core.Tracer) and bool(jnp.any(mask < 0)):
        raise ValueError(f"mask holds negative rollout weights ({mask.min()!r} the smallest): "
                         f"weights are 0/1 or non-negative frequencies")
    dtype = jnp.result_type(X.dtype, U.dtype, jnp.float64)
    w = mask.astype(dtype)
    w = jnp.where(w > 0, w, 0.0)
    valid = (w > 0)[..., None, None]
    return jnp.where(valid, X.astype(dtype), 0.0), jnp.where(valid, U.astype(dtype), 0.0), w


def fit_gmm_on_points(points: jax.Array, pw: jax.Array, key: jax.Array, config: DynamicsConfig,
                      init: GMM | None = None):
    """The prior mixture over transition points [P, D] with weights [P], from k-means++ or
    from the mixture init -> (GMM, loglik: [em_iters] (init: [em_iters_warm]), EM
    iterations run: [])."""
    k_sub, k_em = jax.random.split(key)
    cap = config.max_gmm_points
    if cap is not None and cap < points.shape[0]:
        # Uniform subset of the valid rows (valid ones first); they keep their weights.
        logits = jnp.where(pw > 0, 0.0, -jnp.inf) + jax.random.gumbel(k_sub, pw.shape, points.dtype)
        _, idx = jax.lax.top_k(logits, cap)
        points, pw = points[idx], pw[idx]
    return fit_gmm(
        points,
        k_em,
        config.num_components,
        config.em_iters if init is None else config.em_iters_warm,
        config.gmm_ridge,
        pw,
        min_samples_per_component=config.min_samples_per_component,
        components_from=config.components_from,
        kmeans_iters=config.kmeans_iters,
        tol=config.em_tol,
        init=init,
        return_iterations=True,
    )


def fit_prior_gmm(X: jax.Array, U: jax.Array, mask: jax.Array, key: jax.Array, config: DynamicsConfig,
                  init: GMM | None = None, block: int | None = None):
    """The mixture ``fit_dynamics`` uses for one condition. X: [M, T+1, dx], U: [M, T, du], mask: [M].

    init: a mixture to warm-start EM from (see fit_gmm); block: see transition_points.
    Returns (GMM, loglik: [em_iters], EM iterations run: []).
    """
    X, U, w = _check_condition(X, U, mask, batch=False)
    return fit_gmm_on_points(*_gmm_points(transition_points(X, U, block), w), key, config, init)


def fit_dynamics_from_gmm(
    X: jax.Array, U: jax.Array, mask: jax.Array, gmm: GMM, config: DynamicsConfig,
    block: int | None = None,
) -> LinearGaussianDynamics:
    """Per-timestep NIW fits of one condition given the prior mixture.

    X: [M, T+1, dx], U: [M, T, du], mask: [M] -> LinearGaussianDynamics (F: [T, dx, dx+du], ...).
    block: the state is history-stacked in blocks of this size; only the newest block's
    transition is fitted, the older blocks shift exactly (:func:`expand_history`); the
    mixture gmm is then over the points of transition_points(X, U, block).
    """
    X, U, w = _check_condition(X, U, mask, batch=False)
    dx, du = X.shape[-1], U.shape[-1]
    if block is not None and not (isinstance(block, int) and 0 < block <= dx and dx % block == 0):
        raise ValueError(f"block={block!r}: must be a positive int that divides dx={dx}")
    Z = transition_points(X, U, block)  # [M, T, D]
    points, pw = _gmm_points(Z, w)
    if gmm.means.shape[-1] != Z.shape[-1]:
        raise ValueError(f"gmm has dimension {gmm.means.shape[-1]}, transition points have {Z.shape[-1]}")
    _, scale = weighted_standardizer(points, pw)
    ridge = config.sigma_ridge * scale**2

    # The mixture's covariances are factored once for all timesteps.
    logN = component_log_probs(points, gmm.means, gmm.covs).reshape(*Z.shape[:2], -1)  # [M, T, K]

    def one_step(Zt, logNt):
        prior = _prior_from_log_weights(gmm, _log_weights(logNt, w, gmm.weights, config), config)
        mu, Sigma = niw_posterior(Zt, w, prior, ridge, config.mean == "empirical")
        return condition_on_xu(mu, Sigma, dx + du)

    F, f, Sigma = jax.vmap(one_step, in_axes=(1, 1))(Z, logN)
    if block is not None and block < dx:
        F, f, Sigma = expand_history(F, f, Sigma, dx)
    x0_mean, x0_cov = weighted_mean_cov(X[:, 0], w)
    x0_cov = x0_cov + jnp.diag(ridge[:dx])
    dyn = LinearGaussianDynamics(F=F, f=f, Sigma=Sigma, x0_mean=x0_mean, x0_cov=x0_cov)
    return dyn.replace(status=fit_status(dyn, Z, w, mask))


def fit_status(dyn: LinearGaussianDynamics, Z: jax.Array, w: jax.Array, mask: jax.Array) -> jax.Array:
    """[] int32 STATUS_* of one condition's fit: Z: [M, T, D] its transition points, w: [M]
    the weights used, mask: [M] the weights given."""
    fit_ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in
                                (dyn.F, dyn.f, dyn.Sigma, dyn.x0_mean, dyn.x0_cov)]))
    data_ok = jnp.all(jnp.isfinite(Z) | (w <= 0)[:, None, None])
    negative = jnp.any(jnp.asarray(mask) < 0)
    status = jnp.where(~fit_ok, STATUS_NONFINITE,
                       jnp.where(~data_ok, STATUS_NONFINITE_DATA,
                                 jnp.where(negative, STATUS_NEGATIVE_WEIGHTS, STATUS_OK)))
    return status.astype(jnp.int32)


def fit_dynamics(
    X: jax.Array, U: jax.Array, mask: jax.Array, key: jax.Array, config: DynamicsConfig
) -> LinearGaussianDynamics:
    """Fit one condition's time-varying linear-Gaussian dynamics from its valid rollouts.

    X: [M, T+1, dx]; U: [M, T, du]; mask: [M] (bool or non-negative weights, >= 1 valid);
    key: PRNG key -> LinearGaussianDynamics with F: [T, dx, dx+du], f: [T, dx],
    Sigma: [T, dx, dx], x0_mean: [dx], x0_cov: [dx, dx].
    """
    gmm, *_ = fit_prior_gmm(X, U, mask, key, config)
    return fit_dynamics_from_gmm(X, U, mask, gmm, config)


def fit_shared_prior(X: jax.Array, U: jax.Array, mask: jax.Array, key: jax.Array, config: DynamicsConfig,
                     init: GMM | None = None, block: int | None = None):
    """One mixture over the points of every condition (config.shared_prior).

    X: [N, M, T+1, dx]; U: [N, M, T, du]; mask: [N, M]; init: a mixture to warm-start
    EM from -> (GMM, loglik: [em_iters], EM iterations run: []).
    """
    X, U, w = _check_condition(X, U, mask, batch=True)
    return fit_gmm_on_points(*_gmm_points(transition_points_all(X, U, block), w), key, config, init)


def fit_dynamics_all(
    X: jax.Array, U: jax.Array, mask: jax.Array, key: jax.Array, config: DynamicsConfig
) -> LinearGaussianDynamics:
    """Fit every condition at once; every field gets a leading [N] axis.

    X: [N, M, T+1, dx]; U: [N, M, T, du]; mask: [N, M]. With config.shared_prior one
    mixture over all conditions' points serves every condition's NIW fits; otherwise
    condition i fits its own mixture with key jax.random.split(key, N)[i].
    """
    X, U, w = _check_condition(X, U, mask, batch=True)
    if config.shared_prior:
        gmm, *_ = fit_shared_prior(X, U, w, key, config)
        fit = lambda X, U, w: fit_dynamics_from_gmm(X, U, w, gmm, config)
        dyn = jax.vmap(fit)(X, U, w)
    else:
        keys = jax.random.split(key, X.shape[0])
        dyn = jax.vmap(lambda X, U, w, k: fit_dynamics(X, U, w, k, config))(X, U, w, keys)
    # the weights given, not the clipped ones, decide STATUS_NEGATIVE_WEIGHTS
    negative = jnp.any(jnp.asarray(mask) < 0, axis=-1)
    return dyn.replace(status=jnp.where(negative & (dyn.status == STATUS_OK), STATUS_NEGATIVE_WEIGHTS,
                                        dyn.status).astype(jnp.int32))
