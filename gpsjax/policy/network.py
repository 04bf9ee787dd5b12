"""The paper's gated ReLU policy (§3.5, Figure 2), in Flax linen.

    z = (x - x_mean) / x_std                      normalized input, [dx]
    h = relu(W1 z + b1)                           dx hidden units, [dx]
    y = W2 (h * z) + b2                           element-wise gate, then linear, [du]
    u = u_mean + u_std * y                        control in raw units, [du]

The paper writes the hidden unit as ``max(x . w_i, 0)`` with no bias, but its
network ran in Caffe, whose InnerProduct layer has a bias by default. The bias
matters: without it ``y - b2`` is positively homogeneous of degree 2 in ``z``
and cannot represent a linear controller ``u = u_hat + L (x - x_hat)`` around
the data's mean. ``hidden_bias=True`` is the default; ``False`` gives the
formula as printed.

The normalization (x_mean, x_std, u_mean, u_std) lives in :class:`PolicyParams`
next to the network weights, so a saved policy runs on raw states. It is fixed
at :func:`init_policy`: the optimizer only ever sees ``params.net`` (see
``gpsjax.policy.fit``), never the normalization.
"""

from __future__ import annotations

from flax import linen as nn
from flax import struct
import functools

import jax
import jax.numpy as jnp


class GatedReLU(nn.Module):
    """z: [..., dx] (normalized) -> y: [..., du] (normalized).

    kernel_scale, bias_init: the hidden layer's initialization (see init_policy).
    """

    du: int
    hidden_bias: bool = True
    param_dtype: jnp.dtype = jnp.float64
    kernel_scale: float = 0.1
    bias_init: float = 1.0

    @nn.compact
    def __call__(self, z: jax.Array) -> jax.Array:
        h = nn.relu(
            nn.Dense(
                z.shape[-1],
                use_bias=self.hidden_bias,
                param_dtype=self.param_dtype,
                kernel_init=nn.initializers.variance_scaling(self.kernel_scale**2, "fan_in", "truncated_normal"),
                bias_init=nn.initializers.constant(self.bias_init),
                name="hidden",
            )(z)
        )
        return nn.Dense(self.du, param_dtype=self.param_dtype, name="out")(h * z)


class MLP(nn.Module):
    """z: [..., dx] (normalized) -> y: [..., du] (normalized): a tanh multilayer perceptron.

    The other network of the policy seam (``GPSConfig.network = "mlp"``): a new network is
    one module here and one entry of NETWORKS.
    """

    du: int
    hidden: tuple = (32, 32)
    param_dtype: jnp.dtype = jnp.float64

    @nn.compact
    def __call__(self, z: jax.Array) -> jax.Array:
        for i, width in enumerate(self.hidden):
            z = nn.tanh(nn.Dense(width, param_dtype=self.param_dtype, name=f"hidden_{i}")(z))
        return nn.Dense(self.du, param_dtype=self.param_dtype, name="out")(z)


NETWORKS = {"gated_relu": GatedReLU, "mlp": MLP}


@struct.dataclass
class PolicyParams:
    """A gated ReLU policy that runs on raw states.

    net: Flax variables ``{'params': {'hidden': {'kernel': [dx, dx], 'bias': [dx]},
    'out': {'kernel': [dx, du], 'bias': [du]}}}`` (the only trained part);
    x_mean, x_std: [dx]; u_mean, u_std: [du] (fixed at init).
    hidden_bias: static; whether the hidden layer has a bias.
    network: static; the key of the network in NETWORKS (net's layout is that module's).
    Leading batch axes (seeds) come from vmap.
    """

    net: dict
    x_mean: jax.Array
    x_std: jax.Array
    u_mean: jax.Array
    u_std: jax.Array
    hidden_bias: bool = struct.field(pytree_node=False, default=True)
    network: str = struct.field(pytree_node=False, default="gated_relu")

    @property
    def dx(self) -> int:
        return self.x_mean.shape[-1]

    @property
    def du(self) -> int:
        return self.u_mean.shape[-1]

    @property
    def module(self) -> nn.Module:
        if self.network == "gated_relu":
            return GatedReLU(du=self.du, hidden_bias=self.hidden_bias, param_dtype=self.x_mean.dtype)
        return NETWORKS[self.network](du=self.du, param_dtype=self.x_mean.dtype)


def _mean_std(A: jax.Array, floor: float) -> tuple[jax.Array, jax.Array]:
    A = A.reshape(-1, A.shape[-1])
    return jnp.mean(A, axis=0), jnp.maximum(jnp.std(A, axis=0), floor)


def init_policy(
    key: jax.Array,
    X: jax.Array,
    U: jax.Array,
    *,
    std_floor: float = 1e-3,
    hidden_bias: bool = True,
    kernel_scale: float = 0.1,
    bias_init: float = 1.0,
    network: str = "gated_relu",
) -> PolicyParams:
    """A fresh policy, its normalization taken from data.

    X: [..., dx] states; U: [..., du] controls (any leading axes, e.g. [N, T]).
    std_floor: lower bound on x_std and u_std, in each entry's own units (a
    state entry that never varies, such as the fill before the pour, would
    otherwise divide by zero).
    kernel_scale, bias_init: the hidden layer starts with weights of std
    ``kernel_scale / sqrt(dx)`` and biases ``bias_init``, so every unit is on
    and the gate nearly linear: the policy starts close to a linear controller
    ``u = u_mean + u_std W2 diag(b1) z``, the family of the iLQG controllers it
    is fitted to. (Flax's default init, unit-variance weights and zero biases,
    switches half the units off on any input and fits a linear controller
    about ten times worse in the same number of steps.)
    network: a key of NETWORKS; the other networks take Flax's default init (kernel_scale,
    bias_init and hidden_bias are the gated ReLU's).
    """
    if network not in NETWORKS:
        raise ValueError(f"network={network!r}: must be one of {tuple(NETWORKS)}")
    if X.ndim < 1 or U.ndim < 1 or X.shape[-1] < 1 or U.shape[-1] < 1:
        raise ValueError(f"X and U need a last axis of size >= 1, got X {X.shape}, U {U.shape}")
    if X.shape[:-1] != U.shape[:-1] or X.size == 0:
        raise ValueError(f"X {X.shape} and U {U.shape} must share (non-empty) leading axes")
    if not std_floor > 0:
        raise ValueError(f"std_floor must be > 0, got {std_floor}")
    if not kernel_scale >= 0:
        raise ValueError(f"kernel_scale must be >= 0, got {kernel_scale}")
    X = jnp.asarray(X, dtype=jnp.float64)
    U = jnp.asarray(U, dtype=jnp.float64)
    x_mean, x_std = _mean_std(X, std_floor)
    u_mean, u_std = _mean_std(U, std_floor)
    if network == "gated_relu":
        module = GatedReLU(
            du=U.shape[-1], hidden_bias=hidden_bias, param_dtype=X.dtype, kernel_scale=kernel_scale, bias_init=bias_init
        )
    else:
        module = NETWORKS[network](du=U.shape[-1], param_dtype=X.dtype)
    net = module.init(key, jnp.zeros(X.shape[-1], X.dtype))
    return PolicyParams(net=net, x_mean=x_mean, x_std=x_std, u_mean=u_mean, u_std=u_std, hidden_bias=hidden_bias,
                        network=network)


def network_of(name: str):
    """init_policy for the network NETWORKS[name] (init_policy itself for the gated ReLU)."""
    if name not in NETWORKS:
        raise ValueError(f"network={name!r}: must be one of {tuple(NETWORKS)}")
    return init_policy if name == "gated_relu" else functools.partial(init_policy, network=name)


def policy_apply(params: PolicyParams, x: jax.Array) -> jax.Array:
    """u = pi(x; params). x: [dx] raw state -> u: [du] raw control.

    Extra leading axes of x pass through ([B, dx] -> [B, du]); vmap works too.
    """
    if x.ndim < 1 or x.shape[-1] != params.dx:
        raise ValueError(f"x must have last axis dx = {params.dx}, got shape {x.shape}")
    return apply_normalized(params, normalize(params, x))


def normalize(params: PolicyParams, x: jax.Array) -> jax.Array:
    """The network's input z = (x - x_mean) / x_std. x: [..., dx] raw -> z: [..., dx]."""
    return (x - params.x_mean) / params.x_std


def apply_normalized(params: PolicyParams, z: jax.Array) -> jax.Array:
    """u = pi on a normalized input (policy_apply after normalize). z: [..., dx] -> u: [..., du].

    Why apart: a policy fit normalizes its training set once, not in every step."""
    return params.u_mean + params.u_std * params.module.apply(params.net, z)


def policy_linearize(params: PolicyParams, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """pi around x: pi(x + dx) ~ u + J dx. x: [dx] -> (u: [du], J: [du, dx]).

    For the policy-deviation term of the iLQG cost; vmap over timesteps.
    """
    if x.ndim != 1:
        raise ValueError(f"x must have shape [dx], got {x.shape}; vmap over leading axes")
    u = policy_apply(params, x)
    J = jax.jacfwd(lambda y: policy_apply(params, y))(x)
    return u, J
