"""Full-covariance Gaussian mixture fitted by EM: an iteration cap compiled in, an optional
convergence test and warm start.

The GPS data buffer has a fixed size inside one jit, with rollouts not yet
collected masked out; so every function here takes per-row ``weights`` and a
row of weight 0 has no influence at all, whatever it holds (zeros, huge values,
NaN: masked rows are replaced by zeros before any arithmetic).

Choices (documented because the numbers mix grams, 0..400, with radians):

- **Weights** are frequency weights: a row of weight 2 counts as the row twice;
  0 masks a row out. The reported log-likelihood is the weighted *mean*
  ``sum_i w_i log p(x_i) / sum_i w_i`` (scikit-learn's ``score``), in the data's
  own units.
- **Standardization.** EM runs on data shifted by the weighted mean and divided
  by the weighted standard deviation of each dimension (a dimension with no
  spread is divided by 1), and the mixture is mapped back. The covariance
  ``ridge`` is therefore relative: ``ridge * I`` in standardized units, i.e.
  ``ridge * s_d**2`` on dimension d in the data's units, meaningful for grams and
  radians alike.
- **Initialization** from a PRNG key: weighted k-means++ seeding, a few Lloyd
  iterations, then hard responsibilities; the first EM iteration starts from
  its M-step.
- **Active components.** ``min_samples_per_component > 0`` switches off
  components the data cannot support: only the first
  ``clip(floor(sum(w) / min_samples_per_component), 1, K)`` components are used
  (a traced number, so one compiled program serves a growing buffer); the rest
  get weight 0 and finite placeholder parameters. With ``components_from > 0``
  the count starts at 1 there and grows by one every ``min_samples_per_component``
  points beyond: ``clip(floor((sum(w) - components_from) / min_samples_per_component)
  + 1, 1, K)`` (GPS's first fit, whose points are fewest, then gets one component).
- **Dead components** (an active component whose mass falls below 1/1000 of an
  even share, ``N_k <= 1e-3 sum(w) / K_active``) are re-seeded at a random valid
  row with the global covariance and an even share of the weight, never NaN.
  A re-seed may lower the log-likelihood at that iteration; without one the
  trace never decreases beyond the O(ridge) effect of the ridge.
"""

from __future__ import annotations

import math
import numbers

from flax import struct
import jax
from jax import lax
import jax.numpy as jnp
from jax.scipy.special import logsumexp

from gpsjax.dynamics.gaussian import _safe_log, _tiny, component_log_probs, second_moments, weighted_mean_cov

# A component is dead below this fraction of an even share of the total weight.
_DEAD_FRACTION = 1e-3


@struct.dataclass
class GMM:
    """Gaussian mixture: weights: [K]; means: [K, D]; covs: [K, D, D].

    Components with weight 0 are switched off (see ``min_samples_per_component``).
    """

    weights: jax.Array
    means: jax.Array
    covs: jax.Array

    def component_log_prob(self, x: jax.Array) -> jax.Array:
        """log N(x | mean_k, cov_k) without the mixing weight. x: [D] -> [K]."""
        return component_log_probs(x[None], self.means, self.covs)[0]

    def log_prob(self, x: jax.Array) -> jax.Array:
        """log sum_k weight_k N(x | mean_k, cov_k). x: [D] -> []."""
        return logsumexp(self.component_log_prob(x) + _safe_log(self.weights))


def weighted_standardizer(data: jax.Array, weights: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per-dimension weighted mean and standard deviation (1 where a dimension has no spread).

    data: [N, D] (masked rows already finite), weights: [N] -> center: [D], scale: [D].
    """
    W = jnp.maximum(jnp.sum(weights), _tiny(data))
    center = weights @ data / W
    var = weights @ (data - center) ** 2 / W
    # Rounding leaves a constant column with var ~ (eps * |center|)^2, not 0.
    flat = var <= (1e-10 * jnp.maximum(jnp.abs(center), 1.0)) ** 2
    return center, jnp.where(flat, 1.0, jnp.sqrt(jnp.where(flat, 1.0, var)))


def _check_positive(name: str, value, *, integer: bool = False, allow_zero: bool = False) -> None:
    if not integer and isinstance(value, jax.Array):
        if value.ndim != 0:
            raise ValueError(f"{name} must be a scalar, got shape {value.shape}")
        if isinstance(value, jax.core.Tracer):
            return  # a traced hyperparameter is the caller's to keep valid
        value = float(value)
    kind = numbers.Integral if integer else numbers.Real
    if isinstance(value, bool) or not isinstance(value, kind):
        raise ValueError(f"{name} must be a{'n integer' if integer else ' real number'}, got {value!r}")
    if not (value >= 0 if allow_zero else value > 0) or not math.isfinite(value):
        raise ValueError(f"{name} must be {'>= 0' if allow_zero else '> 0'} and finite, got {value!r}")


def _sq_dists(z: jax.Array, centers: jax.Array) -> jax.Array:
    """Squared distances without an [N, K, D] temporary. z: [N, D], centers: [K, D] -> [N, K]."""
    d2 = jnp.sum(z * z, 1)[:, None] - 2.0 * z @ centers.T + jnp.sum(centers * centers, 1)[None]
    return jnp.maximum(d2, 0.0)


def _sample_row(p: jax.Array, u: jax.Array) -> jax.Array:
    """Index of a row drawn with probability proportional to p >= 0 (sum > 0), by inverse CDF.

    p: [N], u: [] uniform in [0, 1) -> []. Rows with p = 0 are never drawn.
    """
    c = jnp.cumsum(p)
    return jnp.minimum(jnp.searchsorted(c, u * c[-1], side="right"), p.shape[0] - 1)


def _kmeans_init(u, z, w, active, num_components, kmeans_iters):
    """Hard initial responsibilities [N, K] from weighted k-means++ and Lloyd iterations.

    u: [K] uniforms in [0, 1), one per seeded center.
    """
    first = _sample_row(w, u[0])
    centers0 = jnp.zeros((num_components, z.shape[1]), z.dtype).at[0].set(z[first])
    d2_0 = jnp.sum((z - z[first]) ** 2, 1)

    def seed(carry, inp):
        centers, d2 = carry
        j, uj = inp
        p = w * d2
        # All valid rows already chosen as centers: fall back on the weights alone.
        c = z[_sample_row(jnp.where(jnp.sum(p) > 0, p, w), uj)]
        return (centers.at[j].set(c), jnp.minimum(d2, jnp.sum((z - c) ** 2, 1))), None

    (centers, _), _ = lax.scan(seed, (centers0, d2_0), (jnp.arange(1, num_components), u[1:]))

    def assign(centers):
        d2 = jnp.where(active[None], _sq_dists(z, centers), jnp.inf)
        return jax.nn.one_hot(jnp.argmin(d2, 1), num_components, dtype=z.dtype)

    def lloyd(centers, _):
        a = assign(centers) * w[:, None]
        count = jnp.sum(a, 0)
        new = a.T @ z / jnp.maximum(count, _tiny(z))[:, None]
        return jnp.where((count > 0)[:, None], new, centers), None

    centers, _ = lax.scan(lloyd, centers, None, length=kmeans_iters)
    return assign(centers)


def _m_step(u, z, w, r, active, num_active, ridge, global_cov):
    """Weighted M-step with re-seeding of dead components; standardized units.

    u: [K] uniforms in [0, 1) that pick the rows a dead component is re-seeded at.
    """
    N, D = z.shape
    W = jnp.maximum(jnp.sum(w), _tiny(z))
    wr = w[:, None] * r
    Nk = jnp.sum(wr, 0)
    Nk_safe = jnp.maximum(Nk, _tiny(z))
    means = wr.T @ z / Nk_safe[:, None]
    # Second moments about the standardized origin, then the mean removed: no centred
    # [K, N, D] differences. z is standardized and the ridge is >= 1e-6-ish, so the
    # cancellation costs at most ~eps |mean|^2 / ridge relative.
    covs = second_moments(wr, z) / Nk_safe[:, None, None] - means[:, :, None] * means[:, None, :]
    covs = 0.5 * (covs + jnp.swapaxes(covs, 1, 2)) + ridge * jnp.eye(D, dtype=z.dtype)

    dead = active & (Nk <= _DEAD_FRACTION * W / num_active)
    idx = jax.vmap(_sample_row, in_axes=(None, 0))(w, u)
    means = jnp.where(dead[:, None], z[idx], means)
    covs = jnp.where(dead[:, None, None], global_cov, covs)
    pi = jnp.where(dead, 1.0 / num_active, Nk / W)
    pi = jnp.where(active, pi, 0.0)
    pi = pi / jnp.sum(pi)
    # Switched-off components keep finite placeholders so every output is finite.
    means = jnp.where(active[:, None], means, 0.0)
    covs = jnp.where(active[:, None, None], covs, global_cov)
    return pi, means, covs


def _e_step(z, w, pi, means, covs):
    """Responsibilities [N, K] and weighted mean log-likelihood (standardized units)."""
    logp = component_log_probs(z, means, covs) + _safe_log(pi)[None]
    ll = logsumexp(logp, axis=1)
    r = jnp.exp(logp - ll[:, None])
    W = jnp.maximum(jnp.sum(w), _tiny(z))
    return r, jnp.sum(w * ll) / W


def fit_gmm(
    data: jax.Array,
    key: jax.Array,
    num_components: int,
    num_iters: int,
    ridge: float,
    weights: jax.Array | None = None,
    *,
    min_samples_per_component: float = 0.0,
    components_from: float = 0.0,
    kmeans_iters: int = 10,
    tol: float = 0.0,
    init: GMM | None = None,
    return_iterations: bool = False,
):
    """EM for a full-covariance Gaussian mixture, at most ``num_iters`` iterations.

    data: [N, D]; key: PRNG key; weights: [N] non-negative frequency weights (None = all 1,
    0 = masked out; at least one must be positive). ridge is relative to each dimension's
    spread (see the module docstring). min_samples_per_component > 0 caps the number of
    active components at sum(weights) / min_samples_per_component; components_from > 0
    (with it) counts them from 1 at that total weight (the module docstring).

    tol > 0 stops EM once an iteration raises the weighted mean log-likelihood by less
    than tol (scikit-learn's test; a re-seed, which may lower it, never stops it), after
    at least 2 iterations; tol = 0 runs all num_iters. init: a mixture (data units, K
    components) to start from instead of k-means++: its responsibilities are the first
    M-step's (GPS warm-starts each iteration's prior from the last one).

    Returns (gmm, loglik) or, with return_iterations, (gmm, loglik, iterations):
    gmm in the data's units (weights: [K], means: [K, D], covs: [K, D, D]); loglik:
    [num_iters], the weighted mean log-likelihood after each iteration, the entries
    past an early stop holding the final value (loglik[-1] is that of the returned
    mixture); iterations: [] int32, the EM iterations run.
    """
    _check_hyperparameters(num_components, num_iters, ridge, min_samples_per_component, components_from,
                           kmeans_iters, tol)
    x, w, valid, dtype = _weighted_data(data, weights)
    K = num_components
    num_active, active = _active_components(jnp.sum(w), K, min_samples_per_component, dtype, components_from)
    center, scale, z, global_cov = _standardized(x, w, valid, ridge)

    # All the randomness in one draw (each random-number call costs compile time).
    u = jax.random.uniform(key, (num_iters + 1, K), dtype)
    if init is None:
        r0 = _kmeans_init(u[0], z, w, active, K, kmeans_iters)
    else:
        r0 = _responsibilities_of(init, z, w, active, center, scale)
    pi, means, covs, ll, iters = _em(u, z, w, r0, active, num_active, ridge, global_cov, num_iters, tol)
    gmm = GMM(
        weights=pi,
        means=center + means * scale,
        covs=covs * scale[:, None] * scale[None, :],
    )
    # Density in the data's units: divide by the Jacobian of the standardization.
    ll = ll - jnp.sum(jnp.log(scale))
    return (gmm, ll, iters) if return_iterations else (gmm, ll)


def _check_hyperparameters(num_components, num_iters, ridge, min_samples_per_component, components_from,
                           kmeans_iters, tol):
    """fit_gmm's hyperparameters checked (ValueError naming the bad one)."""
    _check_positive("num_components", num_components, integer=True)
    _check_positive("num_iters", num_iters, integer=True)
    _check_positive("ridge", ridge)
    _check_positive("min_samples_per_component", min_samples_per_component, allow_zero=True)
    _check_positive("components_from", components_from, allow_zero=True)
    _check_positive("kmeans_iters", kmeans_iters, integer=True, allow_zero=True)
    _check_positive("tol", tol, allow_zero=True)


def _active_components(W, K: int, min_samples_per_component, dtype, components_from=0.0):
    """The components the total weight W supports (see the module docstring) ->
    (num_active: [] of dtype, active: [K] bool, the first num_active)."""
    msc = jnp.asarray(min_samples_per_component, dtype)
    start = jnp.asarray(components_from, dtype)
    per = jnp.where(msc > 0, msc, 1.0)
    supported = jnp.where(start > 0, jnp.floor((W - start) / per) + 1, jnp.floor(W / per))
    capped = jnp.clip(supported, 1, K)
    num_active = jnp.where(msc > 0, capped, K).astype(dtype)
    return num_active, jnp.arange(K) < num_active


def _standardized(x, w, valid, ridge):
    """The data in standardized units -> (center: [D], scale: [D], z: [N, D] with masked
    rows 0, global_cov: [D, D] of z plus the ridge)."""
    D = x.shape[1]
    center, scale = weighted_standardizer(x, w)
    z = jnp.where(valid[:, None], (x - center) / scale, 0.0)
    _, global_cov = weighted_mean_cov(z, w)
    global_cov = global_cov + ridge * jnp.eye(D, dtype=x.dtype)
    return center, scale, z, global_cov


def _weighted_data(data, weights):
    """fit_gmm's data [N, D] and weights [N] checked -> (x: the data with masked rows 0,
    w: the weights with masked ones 0, valid: [N] w > 0, dtype)."""
    data = jnp.asarray(data)
    if data.ndim != 2 or data.shape[0] < 1 or data.shape[1] < 1:
        raise ValueError(f"data must have shape [N, D] with N, D >= 1, got shape {data.shape}")
    N, D = data.shape
    dtype = jnp.result_type(data.dtype, jnp.float64)
    data = data.astype(dtype)
    if weights is None:
        w = jnp.ones((N,), dtype)
    else:
        w = jnp.asarray(weights)
        if w.shape != (N,):
            raise ValueError(f"weights must have shape ({N},) to match data {data.shape}, got {w.shape}")
        w = w.astype(dtype)
    valid = w > 0
    w = jnp.where(valid, w, 0.0)
    x = jnp.where(valid[:, None], data, 0.0)
    return x, w, valid, dtype


def _responsibilities_of(init: GMM, z, w, active, center, scale):
    """The first M-step's responsibilities from a mixture in the data's units (warm start)."""
    K, D = active.shape[0], z.shape[1]
    if init.means.shape != (K, D):
        raise ValueError(f"init has means of shape {init.means.shape}, expected {(K, D)}")
    zm = (init.means - center) / scale
    zc = init.covs / (scale[:, None] * scale[None, :])  # a fit's covs carry their ridge
    pi0 = jnp.where(active, init.weights, 0.0)
    r0, _ = _e_step(z, w, pi0 / jnp.maximum(jnp.sum(pi0), _tiny(z)), zm, zc)
    return r0


def _em(u, z, w, r0, active, num_active, ridge, global_cov, num_iters: int, tol: float):
    """EM from the responsibilities r0 (standardized units) -> (pi, means, covs, loglik:
    [num_iters], iterations); see fit_gmm."""
    K, D = active.shape[0], z.shape[1]
    dtype = z.dtype

    def step(carry):
        r, _, _, _, ll, k = carry
        pi, means, covs = _m_step(u[k + 1], z, w, r, active, num_active, ridge, global_cov)
        r, llk = _e_step(z, w, pi, means, covs)
        return r, pi, means, covs, jnp.where(jnp.arange(num_iters) >= k, llk, ll), k + 1

    def go(carry):
        ll, k = carry[4], carry[5]
        rise = ll[jnp.maximum(k - 1, 0)] - ll[jnp.maximum(k - 2, 0)]
        return (k < num_iters) & ((k < 2) | (rise >= tol) | (rise < 0) | (tol <= 0))

    # The zeros computed from r0, so that under vmap every carry is batched from the start:
    # the loop's test reads the log-likelihoods, so all of them end up batched, and the
    # while loop's batching rule finds that by a fixed point, batching the body once per
    # round (in the tests' tiny GPS iteration, 0.56 s of its trace in this loop's batching
    # rule, 0.15 s with these zeros; the compiled run time the same). isnan, not 0 * r0, so
    # that a NaN in r0 (non-finite data) leaves the count at 0.
    nan = jnp.isnan(r0[0, 0])
    zf, zi = 0 * nan.astype(dtype), 0 * nan.astype(jnp.int32)
    carry = (r0, jnp.zeros((K,), dtype) + zf, jnp.zeros((K, D), dtype) + zf, jnp.zeros((K, D, D), dtype) + zf,
             jnp.zeros((num_iters,), dtype) + zf, jnp.zeros((), jnp.int32) + zi)
    if tol > 0:
        _, pi, means, covs, ll, iters = lax.while_loop(go, step, carry)
    else:  # a scan of known length: cheaper to compile and to differentiate
        _, pi, means, covs, ll, iters = lax.fori_loop(0, num_iters, lambda _, c: step(c), carry)
    return pi, means, covs, ll, iters
