"""Fitting the policy to the iLQG trajectories (§3.5 of the paper).

The training set of one fit is, for every condition n and timestep t, the
trajectory point (x_hat_t, u_hat_t) plus S samples drawn from a small Gaussian
around x_hat_t and labelled with the controller's gains:

    x ~ N(x_hat_t, diag(scale^2)),   u = u_hat_t + K_t (x - x_hat_t),

with ``scale = sample_scale * x_std`` (x_std: the policy's fixed input
normalization, so the spread is relative to the data's in every entry, radians
and grams alike). The squared error is minimized with optax for a fixed
``num_steps`` inside ``lax.scan``, warm-started from the given parameters and
optimizer state.

Loss. With e = (pi(x) - u) / u_std (the error in normalized output units):
``mean_p e^T e`` by default; with ``use_precision`` each point's error is
weighted by its controller's precision (Q_uu in iLQG, the inverse of the
controller covariance, as GPS codes weight their policy regression):
``mean_p e^T W_p e`` with ``W = D P D / c``, D = diag(u_std), and
``c = mean_{n,t} tr(D P D) / du``. The scalar c leaves the minimizer unchanged
and keeps the loss on the scale of the unweighted one, so one learning rate
serves both.

Only ``params.net`` is optimized; the normalization in ``PolicyParams`` is never
seen by optax (``init_opt_state`` and the update both act on ``params.net``).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import optax

from gpsjax.control.controller import LinearGaussianController, Trajectory
from gpsjax.config import check_bools, check_choice, check_ints, check_numbers, check_optional_ints
from gpsjax.policy.network import PolicyParams, apply_normalized, normalize

_OPTIMIZERS = ("adam", "sgd")
_FLOAT_DTYPES = ("float32", "float64")  # sample_dtype's and step_dtype's choices

# The status of a fit (metrics["status"], [] int32), numbered as the dynamics fit's.
STATUS_OK = 0
STATUS_NONFINITE_DATA = 2  # the training set (x, u, W) holds NaN or inf
STATUS_NONFINITE = 3  # the fitted parameters, the optimizer state or the final loss are not finite


@dataclasses.dataclass(frozen=True)
class PolicyFitConfig:
    """Settings of one policy fit (static under jit).

    num_steps: optimizer steps per fit (inside lax.scan). GPS calls the fit 10
      times per iteration, warm-started, so a fit is short.
    learning_rate: optax step size.
    samples_per_point: S, samples drawn around each x_hat_t (0: trajectory points only).
    sample_scale: std of those samples relative to the policy's x_std.
    use_precision: weight each error by its controller's precision (``precision``
      argument of :func:`fit_policy`, required then).
    optimizer: "adam" (default) or "sgd".
    sample_dtype: "float64" (default) or "float32": the precision in which the samples'
      standard normal noise is drawn (then scaled and added to x_hat in float64). The noise
      only spreads the points, so float32's 24 bits would do; it takes half the random bits
      and a cheaper inverse erf (a candidate default: docs/study.md, "float32 sample noise").
    batch_size: points per step, at most all of them (consecutive windows of a walk through
      the points, minibatch_indices, so none repeats before all were used); None: the
      full batch every step. The default, 1024, is about a tenth of the paper's
      10 x 50 x 21 points: on a CPU a step costs about 5x less than a full-batch
      one and fits the benchmark's linear controller as well (benchmarks/policy.md);
      smaller problems get full batches anyway.
    step_dtype: "float64" (default) or "float32": the precision of the optimizer's steps.
      float32 runs them on float32 copies of the network, its optimizer state, the
      normalization and the training set (the paper's Caffe trained in float32), and casts
      the network and the optimizer state back after the last step; the training set and
      its draws stay float64, and the metrics' full-batch losses are computed on the float32
      copies (at 1,024 seeds a float64 pass over the 63,000 points of a seed's fit wrote
      8 GB). Why: on a GPU the steps are bound by memory bandwidth, 22 % of a 1,024-seed
      iteration's kernel time in float64 (BENCHMARKS.md); float32 took that iteration from
      5.44 to 4.91 s on an H200.
    """

    num_steps: int = 200
    learning_rate: float = 1e-2
    samples_per_point: int = 20
    sample_scale: float = 0.1
    use_precision: bool = False
    optimizer: str = "adam"
    batch_size: int | None = 1024
    sample_dtype: str = "float64"
    step_dtype: str = "float64"

    def __post_init__(self):
        check_ints(self, ("num_steps",))
        check_ints(self, ("samples_per_point",), lo=0)
        check_numbers(self, ("learning_rate",))
        check_numbers(self, ("sample_scale",), positive=False)
        check_bools(self, ("use_precision",))
        check_choice(self, "optimizer", _OPTIMIZERS)
        check_choice(self, "sample_dtype", _FLOAT_DTYPES)
        check_choice(self, "step_dtype", _FLOAT_DTYPES)
        check_optional_ints(self, ("batch_size",))


def make_optimizer(config: PolicyFitConfig) -> optax.GradientTransformation:
    if config.optimizer == "adam":
        return optax.adam(config.learning_rate)
    return optax.sgd(config.learning_rate)


def init_opt_state(params: PolicyParams, config: PolicyFitConfig) -> optax.OptState:
    """Optimizer state for ``params.net`` (the normalization is not optimized)."""
    return make_optimizer(config).init(params.net)


def _draw_point(key, x_hat, u_hat, K, S, scale, noise_dtype):
    """x_hat: [dx], u_hat: [du], K: [du, dx], scale: [dx] -> x: [S, dx], u: [S, du]; the
    standard normal noise drawn in noise_dtype."""
    z = jax.random.normal(key, (S, x_hat.shape[-1]), noise_dtype).astype(x_hat.dtype)
    x = x_hat + scale * z
    u = u_hat + (x - x_hat) @ K.T
    return x, u


def _check_trajectories(X_hat, U_hat, K, dx=None):
    if X_hat.ndim != 3:
        raise ValueError(f"X_hat must be [N, T, dx], got shape {X_hat.shape}")
    N, T, dx_ = X_hat.shape
    if dx is not None and dx_ != dx:
        raise ValueError(f"X_hat has dx = {dx_}, the policy has dx = {dx}")
    if U_hat.ndim != 3 or U_hat.shape[:2] != (N, T):
        raise ValueError(f"U_hat must be [N, T, du] = [{N}, {T}, du], got shape {U_hat.shape}")
    du = U_hat.shape[-1]
    if K.shape != (N, T, du, dx_):
        raise ValueError(f"K must be [N, T, du, dx] = {(N, T, du, dx_)}, got shape {K.shape}")
    return N, T, dx_, du


def draw_samples(
    key: jax.Array, X_hat: jax.Array, U_hat: jax.Array, K: jax.Array, S: int, scale: jax.Array,
    noise_dtype=None,
) -> tuple[jax.Array, jax.Array]:
    """S samples around each trajectory point, labelled by the gains.

    X_hat: [N, T, dx]; U_hat: [N, T, du]; K: [N, T, du, dx]; scale: [dx] (std per entry);
    noise_dtype: the dtype the standard normal noise is drawn in (default X_hat's).
    Returns x: [N, T, S, dx] ~ N(x_hat_t, diag(scale^2)) and
    u: [N, T, S, du] = u_hat_t + K_t (x - x_hat_t).
    """
    N, T, dx, _ = _check_trajectories(X_hat, U_hat, K)
    if not isinstance(S, int) or isinstance(S, bool) or S < 0:
        raise ValueError(f"S must be an int >= 0, got {S!r}")
    scale = jnp.asarray(scale, X_hat.dtype)
    if scale.shape != (dx,):
        raise ValueError(f"scale must be [dx] = [{dx}], got shape {scale.shape}")
    keys = jax.random.split(key, (N, T))
    noise_dtype = X_hat.dtype if noise_dtype is None else jnp.dtype(noise_dtype)
    draw = lambda k, xh, uh, Kt: _draw_point(k, xh, uh, Kt, S, scale, noise_dtype)
    return jax.vmap(jax.vmap(draw))(keys, X_hat, U_hat, K)


def training_set(
    params: PolicyParams,
    X_hat: jax.Array,
    U_hat: jax.Array,
    K: jax.Array,
    key: jax.Array,
    config: PolicyFitConfig,
    precision: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array | None]:
    """The regression data of one fit: trajectory points plus labelled samples.

    Returns x: [P, dx], u: [P, du] with P = N T (S + 1), ordered as [N, T, S + 1]
    with the trajectory point first at each (n, t); and W: [P, du, du] (the
    normalized precision weights, see the module docstring) or None when
    ``config.use_precision`` is off.
    """
    N, T, dx, du = _check_trajectories(X_hat, U_hat, K, params.dx)
    if du != params.du:
        raise ValueError(f"U_hat has du = {du}, the policy has du = {params.du}")
    if config.use_precision:
        if precision is None:
            raise ValueError("config.use_precision is on but precision is None")
        if precision.shape != (N, T, du, du):
            raise ValueError(f"precision must be [N, T, du, du] = {(N, T, du, du)}, got shape {precision.shape}")
    S = config.samples_per_point
    xs, us = draw_samples(key, X_hat, U_hat, K, S, config.sample_scale * params.x_std, config.sample_dtype)
    x = jnp.concatenate([X_hat[:, :, None], xs], axis=2).reshape(-1, dx)
    u = jnp.concatenate([U_hat[:, :, None], us], axis=2).reshape(-1, du)
    if not config.use_precision:
        return x, u, None
    M = params.u_std[:, None] * precision * params.u_std[None, :]
    c = jnp.mean(jnp.trace(M, axis1=-2, axis2=-1)) / du
    W = jnp.broadcast_to((M / c)[:, :, None], (N, T, S + 1, du, du)).reshape(-1, du, du)
    return x, u, W


def _loss(net, params: PolicyParams, z, u, W):
    """The loss on normalized inputs z: [P, dx] (normalize)."""
    e = (apply_normalized(params.replace(net=net), z) - u) / params.u_std
    if W is None:
        return jnp.mean(jnp.sum(e * e, axis=-1))
    return jnp.mean(jnp.einsum("pi,pij,pj->p", e, W, e))


def golden_stride(P: int) -> int:
    """The stride of minibatch_indices: the integer coprime with P nearest to P (sqrt 5 - 1) / 2."""
    a = round(P * (math.sqrt(5.0) - 1.0) / 2.0)
    for d in range(P):
        for c in (a - d, a + d):
            if 0 < c < P and math.gcd(c, P) == 1:
                return c
    return 1  # P = 1


def minibatch_indices(offset, i, B: int, P: int) -> jax.Array:
    """Minibatch i (of B rows) of a walk through P points: rows (a j + offset) mod P for
    j = i B, ..., i B + B - 1, with a = golden_stride(P) coprime with P.

    A bijection of [0, P) per P consecutive rows, so no point repeats before all have
    been used, as with a random permutation; and each minibatch, a golden-ratio (Weyl)
    sequence, spreads evenly over the points' conditions and timesteps. It costs no sort:
    a random permutation of the 63,000 default points was 40 % of GPS's inner loop.
    offset: [] int (random); i: [] int -> [B] int.
    """
    j = i * B + jnp.arange(B)
    return (golden_stride(P) * (j % P) + offset) % P


def _minibatches(x, u, W, key, B: int | None):
    """x: [P, dx], u: [P, du], W: [P, du, du] or None -> batch(i: [] int) = (x, u, W) of
    minibatch i, [B, ...] each (all P rows when B is None).

    Minibatch i holds the rows minibatch_indices(offset, i, B, P) with offset drawn from key.
    The walk is laid out once, with its first B rows again at its end, so that minibatch i
    is the window at (i B) mod P: a slice, the same rows in the same order. Why: on the CPU
    gathering B rows every step cost as much as the rest of the step, and the steps of a
    fit pass over the P points several times."""
    if B is None:
        return lambda i: (x, u, W)
    P = x.shape[0]
    walk = minibatch_indices(jax.random.randint(key, (), 0, P), 0, P, P)
    walk = jnp.concatenate([walk, walk[:B]])
    laid = [None if a is None else a[walk] for a in (x, u, W)]
    window = lambda a, i: None if a is None else jax.lax.dynamic_slice_in_dim(a, (i * B) % P, B)
    return lambda i: tuple(window(a, i) for a in laid)


def regress_policy(
    params: PolicyParams,
    opt_state: optax.OptState,
    x: jax.Array,
    u: jax.Array,
    key: jax.Array,
    config: PolicyFitConfig,
    W: jax.Array | None = None,
    *,
    data_finite: jax.Array | None = None,
) -> tuple[PolicyParams, optax.OptState, dict]:
    """``config.num_steps`` optimizer steps of least squares pi(x) ~ u.

    x: [P, dx]; u: [P, du]; W: [P, du, du] weights on the normalized error or None.
    key: where the minibatches' walk through the points starts (minibatch_indices; unused
    with full batch).
    data_finite: [] bool, whether x, u and W are finite, from a caller that knows it more
    cheaply than a pass over the P points (fit_policy: from the arrays they were drawn
    from); None: checked on x, u and W.
    Returns the new params and optimizer state, and metrics:
    loss: [num_steps] (the loss of the (mini)batch before each step),
    initial_loss, final_loss (full batch, before the first and after the last step),
    mse: mean squared error in raw control units after the fit (unweighted, all points),
    all computed in config.step_dtype (the full-batch ones returned in x's dtype);
    status: [] int32, STATUS_OK, STATUS_NONFINITE_DATA or STATUS_NONFINITE (the worst).
    """
    if x.ndim != 2 or x.shape[-1] != params.dx:
        raise ValueError(f"x must be [P, dx] with dx = {params.dx}, got shape {x.shape}")
    P = x.shape[0]
    if u.shape != (P, params.du):
        raise ValueError(f"u must be [P, du] = {(P, params.du)}, got shape {u.shape}")
    if W is not None and W.shape != (P, params.du, params.du):
        raise ValueError(f"W must be [P, du, du] = {(P, params.du, params.du)}, got shape {W.shape}")
    B = None if config.batch_size is None else min(config.batch_size, P)
    opt = make_optimizer(config)
    grad_fn = jax.value_and_grad(_loss)
    low = _as_dtype(config.step_dtype)
    p_step = low(params)
    x_low, u_low, W_low = low((x, u, W))
    z = normalize(p_step, x_low)  # the inputs normalized once for the fit, not in each step
    batch = _minibatches(z, u_low, W_low, key, B)

    def step(carry, i):
        net, state = carry
        loss, g = grad_fn(net, p_step, *batch(i))
        updates, state = opt.update(g, state, net)
        return (optax.apply_updates(net, updates), state), loss

    carry, losses = jax.lax.scan(step, low((params.net, opt_state)), jnp.arange(config.num_steps))
    metrics = {"loss": losses, **_full_batch(p_step, carry[0], z, u_low, W_low, x.dtype)}
    net, opt_state = _like(carry, (params.net, opt_state))
    params = params.replace(net=net)
    data_finite = _finite((x, u, W)) if data_finite is None else data_finite
    metrics["status"] = _fit_status(data_finite, (params, opt_state, metrics["final_loss"]))
    return params, opt_state, metrics


def _full_batch(params: PolicyParams, net, z, u, W, dtype) -> dict:
    """initial_loss (params.net's), final_loss and mse (net's) over all points z: [P, dx],
    u: [P, du], W, computed in their dtype and returned in dtype."""
    wide = lambda a: a.astype(dtype)
    return {"initial_loss": wide(_loss(params.net, params, z, u, W)), "final_loss": wide(_loss(net, params, z, u, W)),
            "mse": wide(jnp.mean((apply_normalized(params.replace(net=net), z) - u) ** 2))}


def _as_dtype(name: str):
    """tree -> the tree with its floating leaves cast to dtype `name` (the identity where they
    have it already, so a float64 fit traces no casts)."""
    dtype = jnp.dtype(name)
    cast = lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) and a.dtype != dtype else a
    return lambda tree: jax.tree.map(cast, tree)


def _like(tree, ref):
    """tree with every leaf cast to the dtype of ref's leaf."""
    return jax.tree.map(lambda a, r: a if a.dtype == r.dtype else a.astype(r.dtype), tree, ref)


def _finite(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(a)) for a in jax.tree.leaves(tree)
              if jnp.issubdtype(jnp.asarray(a).dtype, jnp.inexact)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def _fit_status(data_finite, result) -> jax.Array:
    status = jnp.where(~_finite(result), STATUS_NONFINITE,
                       jnp.where(~data_finite, STATUS_NONFINITE_DATA, STATUS_OK))
    return status.astype(jnp.int32)


def fit_policy(
    params: PolicyParams,
    opt_state: optax.OptState,
    X_hat: jax.Array,
    U_hat: jax.Array,
    K: jax.Array,
    key: jax.Array,
    config: PolicyFitConfig,
    precision: jax.Array | None = None,
) -> tuple[PolicyParams, optax.OptState, dict]:
    """Fit the policy to the local controllers u = u_hat_t + K_t (x - x_hat_t).

    X_hat: [N, T, dx]; U_hat: [N, T, du]; K: [N, T, du, dx];
    precision: [N, T, du, du] (Q_uu), used only with ``config.use_precision``.
    Pure; jit with ``static_argnames="config"``; vmap over (params, opt_state, key)
    for seeds. Metrics as in :func:`regress_policy` (with its status).
    """
    k_samples, k_batches = jax.random.split(key)
    x, u, W = training_set(params, X_hat, U_hat, K, k_samples, config, precision)
    # x and u are finite where the arrays they are drawn from are (the noise is; overflow
    # aside): a check of those, not a pass over the P points (at 1,024 seeds on a GPU, 7 ms a fit)
    data_finite = _finite((X_hat, U_hat, K, W, params.x_std))
    return regress_policy(params, opt_state, x, u, k_batches, config, W, data_finite=data_finite)


def fit_policy_to_controllers(
    params: PolicyParams,
    opt_state: optax.OptState,
    trajectory: Trajectory,
    controller: LinearGaussianController,
    key: jax.Array,
    config: PolicyFitConfig,
) -> tuple[PolicyParams, optax.OptState, dict]:
    """:func:`fit_policy` on the iLQG output of all conditions.

    trajectory: X [N, T+1, dx], U [N, T, du] (the final state has no control and
    is left out); controller: K [N, T, du, dx] (the paper's L_t), inv_cov
    [N, T, du, du] (Q_uu), the precision used with ``config.use_precision``.
    """
    if trajectory.X.ndim != 3 or trajectory.U.ndim != 3 or trajectory.X.shape[1] != trajectory.U.shape[1] + 1:
        raise ValueError(
            f"trajectory wants X: [N, T+1, dx], U: [N, T, du]; got X {trajectory.X.shape}, U {trajectory.U.shape}"
        )
    precision = controller.inv_cov if config.use_precision else None
    return fit_policy(
        params, opt_state, trajectory.X[:, :-1], trajectory.U, controller.K, key, config, precision
    )
