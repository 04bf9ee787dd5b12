"""The policy networks in plain NumPy, for deployment: no JAX, no Flax.

This file imports only NumPy (and the standard library), so it can be copied on
its own to a robot's computer beside the ``.npz`` that
:func:`gpsjax.trained.export_npz` writes. It computes exactly what
:func:`gpsjax.policy.network.policy_apply` computes (tested to 1e-12), for each network
of ``gpsjax.policy.NETWORKS`` (the ``.npz``'s ``network``; absent: the gated ReLU)::

    z = (x - x_mean) / x_std                      x: [dx] raw augmented state
    y = net(z)                                    [du], the network below
    u = u_mean + u_std * y                        [du] raw command (rad/s)

    gated_relu (the paper's):
        h = relu(z @ hidden_kernel + hidden_bias)     [dx] (no bias: hidden_bias absent)
        y = (h * z) @ out_kernel + out_bias
    mlp (tanh layers hidden_0, hidden_1, ...):
        h = tanh(h @ hidden_i_kernel + hidden_i_bias)  for i = 0, 1, ... (h = z first)
        y = h @ out_kernel + out_bias

The arrays are the Flax layers' parameters, named ``{layer}_{kernel|bias}``; a new
network is one more function in :data:`NETWORK_FORWARDS`.

:class:`NumpyPolicy` keeps the history of raw 4-D observations the way
``gpsjax.history`` and ``gpsjax.gps.history_policy`` do (newest first, padded at
the first step with copies of s_0), so ``u = policy.act(s)`` once per control
step is the policy as it ran on the simulated rig. Usage::

    from numpy_policy import NumpyPolicy
    policy = NumpyPolicy.load("policy.npz")
    policy.reset()                      # before every pour
    u = policy.act(s)                   # s: [4] the rig's observation, u: [1] rad/s

The ``.npz`` holds the arrays above (float64), ``network`` (its name), ``history`` (n),
``obs_dim`` (4), ``max_velocity`` (the rig's command limit, rad/s), ``format_version``
and ``config`` (the run's config as a JSON string, for the record).
"""

from __future__ import annotations

import json

import numpy as np

FORMAT_VERSION = 1
NORMALIZATION_KEYS = ("x_mean", "x_std", "u_mean", "u_std")
WEIGHT_KEYS = ("hidden_kernel", "out_kernel", "out_bias") + NORMALIZATION_KEYS  # the gated ReLU's
OPTIONAL_KEYS = ("hidden_bias",)


def _gated_relu(weights, z):
    """The gated ReLU on normalized z: [..., dx] -> y: [..., du]."""
    pre = z @ weights["hidden_kernel"]
    if "hidden_bias" in weights:
        pre = pre + weights["hidden_bias"]
    return (np.maximum(pre, 0.0) * z) @ weights["out_kernel"] + weights["out_bias"]


def _mlp(weights, z):
    """The tanh MLP on normalized z: [..., dx] -> y: [..., du] (layers hidden_0, hidden_1, ...)."""
    h, i = z, 0
    while f"hidden_{i}_kernel" in weights:
        h = np.tanh(h @ weights[f"hidden_{i}_kernel"] + weights[f"hidden_{i}_bias"])
        i += 1
    return h @ weights["out_kernel"] + weights["out_bias"]


# network name -> (its forward pass on normalized inputs, the arrays it needs)
NETWORK_FORWARDS = {"gated_relu": (_gated_relu, ("hidden_kernel", "out_kernel", "out_bias")),
                    "mlp": (_mlp, ("out_kernel", "out_bias"))}


def network_name(weights) -> str:
    """The network of an export's arrays (``network``; absent: "gated_relu", the first format)."""
    name = str(weights["network"]) if "network" in weights else "gated_relu"
    if name not in NETWORK_FORWARDS:
        raise ValueError(f"network {name!r}: this reader knows {', '.join(NETWORK_FORWARDS)}")
    return name


def forward(weights, x):
    """u = pi(x). weights: the .npz's arrays (a dict or an NpzFile); x: [..., dx] -> u: [..., du]."""
    x = np.asarray(x, np.float64)
    dx = weights["x_mean"].shape[-1]
    if x.ndim < 1 or x.shape[-1] != dx:
        raise ValueError(f"x must have last axis dx = {dx}, got shape {x.shape}")
    z = (x - weights["x_mean"]) / weights["x_std"]
    y = NETWORK_FORWARDS[network_name(weights)][0](weights, z)
    return weights["u_mean"] + weights["u_std"] * y


def load_weights(path) -> dict:
    """The arrays of a policy .npz as a dict; ValueError if any is missing or the version differs."""
    with np.load(path, allow_pickle=False) as f:
        data = {k: f[k] for k in f.files}
    missing = [k for k in NORMALIZATION_KEYS + ("history", "format_version") if k not in data]
    if not missing:
        if int(data["format_version"]) != FORMAT_VERSION:
            raise ValueError(f"{path}: format_version {int(data['format_version'])}, this reader "
                             f"reads {FORMAT_VERSION}")
        try:
            needs = NETWORK_FORWARDS[network_name(data)][1]
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
        missing = [k for k in needs if k not in data]
    if missing:
        raise ValueError(f"{path}: not a gpsjax policy export (missing {', '.join(missing)})")
    return data


class NumpyPolicy:
    """The policy with its own observation history: act(s: [4]) -> u: [du].

    weights: a dict of the .npz's arrays (see the module docstring); n: the history
    length; max_velocity: commands are clipped to +-max_velocity (the rig does the
    same), None for no clipping.
    """

    def __init__(self, weights: dict, n: int, obs_dim: int = 4, max_velocity=None):
        dx = weights["x_mean"].shape[-1]
        if n < 1 or n * obs_dim != dx:
            raise ValueError(f"history n={n} with {obs_dim}-D observations does not match the "
                             f"policy's input dx={dx}")
        self.weights, self.n, self.obs_dim, self.max_velocity = weights, int(n), int(obs_dim), max_velocity
        self.history = None  # [n, obs_dim], newest first; None before the first act

    @classmethod
    def load(cls, path) -> "NumpyPolicy":
        w = load_weights(path)
        mv = float(w["max_velocity"]) if "max_velocity" in w else None
        return cls(w, int(w["history"]), int(w.get("obs_dim", 4)), mv)

    @property
    def config(self) -> dict:
        """The run's config, if the .npz carries it."""
        return json.loads(str(self.weights["config"])) if "config" in self.weights else {}

    def reset(self) -> None:
        """Forget the history (before a new pour)."""
        self.history = None

    def act(self, s):
        """One control step: s: [obs_dim] the raw observation -> u: [du] (rad/s, clipped)."""
        s = np.asarray(s, np.float64)
        if s.shape != (self.obs_dim,):
            raise ValueError(f"observation must have shape ({self.obs_dim},), got {s.shape}")
        if self.history is None:
            self.history = np.tile(s, (self.n, 1))
        else:
            self.history = np.concatenate([s[None], self.history[:-1]], axis=0)
        u = forward(self.weights, self.history.reshape(-1))
        if self.max_velocity is not None:
            u = np.clip(u, -self.max_velocity, self.max_velocity)
        return u
