"""A trained policy as a thing: loaded from a run in one line, run on any rig, exported.

::

    policy = gpsjax.load_policy("runs/pour")          # seed 0, the latest checkpoint
    policy.history, policy.iteration, policy.rig_cfg, policy.task_cfg
    rollout(make_rig(rig_cfg, task_cfg), policy, policy.init(), fill, key)   # a rig policy
    policy.reset(); u = policy.act(s)                 # on a robot: raw 4-D observations
    policy.export_npz("policy.npz")                   # weights + normalization, for NumPy

A run directory is what ``gpsjax.experiment.run_experiment`` (``experiments/pour.py``)
writes: ``checkpoints/experiment_config.json`` and one orbax checkpoint per iteration
whose ``state`` item is the GPS state with a leading seed axis. :func:`load_policy`
restores that item without a target tree (no program is built or compiled) and takes
the one seed's ``params``.

Errors: FileNotFoundError for a missing run or one without checkpoints; ValueError for
a seed or step the run does not have; :class:`IncompatibleCheckpoint` (a ValueError)
for a checkpoint whose config or arrays this version of gpsjax cannot read.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Optional

import jax
import numpy as np

import gpsjax
from gpsjax.config import RigConfig, TaskConfig, from_json
from gpsjax.experiment import CONFIG_FILE, upgrade_config
from gpsjax.gps import rig_policy
from gpsjax.policy import NETWORKS, PolicyParams, policy_apply
from gpsjax.policy import numpy_policy
from gpsjax.rig.rig import OBS_DIM


class IncompatibleCheckpoint(ValueError):
    """A run's checkpoint or config that this version of gpsjax cannot read."""


@dataclasses.dataclass(frozen=True, eq=False)
class TrainedPolicy:
    """A GPS policy with the configuration it was trained in.

    params: the network and its normalization (one seed; arrays [dx], [dx, dx], ...);
    history: n, the policy sees x = [s_t, ..., s_{t-n+1}]: [4 n]; iteration: the GPS
    iteration of the checkpoint; seed: the run's seed; rig_cfg, task_cfg: the rig and
    task it was trained on; config: the run's whole config (results.json's "config",
    with "gps" and "experiment"); run_dir.

    A pytree of the params' arrays (the rest is static). As a rig policy
    (gpsjax.rig.rig.rollout, gpsjax.evaluate): ``init()`` -> carry
    [n, 4] and ``policy(carry, s, t, key) -> (carry, u: [1])``, noise-free, exactly the
    policy of the run's evaluation rollouts. On a robot: ``act(s: [4]) -> u: [1]``
    keeps the history itself (``reset()`` before each pour), in NumPy.
    """

    params: PolicyParams
    history: int
    iteration: int
    seed: int
    rig_cfg: RigConfig
    task_cfg: TaskConfig
    config: dict = dataclasses.field(repr=False)
    run_dir: Optional[Path] = None

    def __post_init__(self):
        if self.params.dx != OBS_DIM * self.history:
            raise IncompatibleCheckpoint(f"the policy's input dx={self.params.dx} does not match "
                                         f"history n={self.history} (dx = {OBS_DIM} n)")

    @property
    def _actor(self) -> numpy_policy.NumpyPolicy:
        """The NumPy policy behind act(), made on first use (not a field: the pytree is params only)."""
        if "_numpy_actor" not in self.__dict__:
            object.__setattr__(self, "_numpy_actor", numpy_policy.NumpyPolicy(
                self.weights(), self.history, OBS_DIM, self.rig_cfg.max_velocity))
        return self.__dict__["_numpy_actor"]

    # -- as a rig policy
    def init(self):
        """The initial carry: an (unused) history [n, 4]; the first step fills it with s_0."""
        return jax.numpy.zeros((self.history, OBS_DIM))

    def __call__(self, carry, s, t, key):
        """policy(carry: [n, 4], s: [4], t, key) -> (carry, u: [1]) (see gpsjax.gps.rig_policy)."""
        return rig_policy(self.params, self.history)(carry, s, t, key)

    def apply(self, x):
        """u = pi(x) on augmented states x: [..., 4 n] -> [..., 1] (gpsjax.policy.policy_apply)."""
        return policy_apply(self.params, jax.numpy.asarray(x))

    # -- on a robot
    def reset(self) -> None:
        """Forget the observation history (before a new pour)."""
        self._actor.reset()

    def act(self, s) -> np.ndarray:
        """One control step on the raw observation s: [4] -> u: [1] (rad/s, clipped to the rig's
        max_velocity). The first call after reset() pads the history with copies of s."""
        return self._actor.act(s)

    # -- export
    def weights(self) -> dict:
        """The arrays of the .npz export: every layer's parameters as ``{layer}_{kernel|bias}``
        and the normalization (numpy float64), and ``network``, the network's name (a str; see
        gpsjax.policy.numpy_policy)."""
        p = jax.device_get(self.params)
        w = {f"{layer}_{name}": a for layer, arrays in p.net["params"].items() for name, a in arrays.items()}
        w.update(x_mean=p.x_mean, x_std=p.x_std, u_mean=p.u_mean, u_std=p.u_std)
        return {**{k: np.asarray(v, np.float64) for k, v in w.items()}, "network": np.str_(p.network)}

    def export_npz(self, path) -> Path:
        """Write the weights, the normalization, n, the rig's max_velocity and the config to
        path (.npz) -> path. Read it back with numpy_policy.NumpyPolicy.load (no JAX)."""
        path = Path(path)
        np.savez(path, **self.weights(), history=np.int64(self.history), obs_dim=np.int64(OBS_DIM),
                 max_velocity=np.float64(self.rig_cfg.max_velocity),
                 format_version=np.int64(numpy_policy.FORMAT_VERSION),
                 config=np.str_(json.dumps({**self.config, "checkpoint": {
                     "iteration": self.iteration, "seed": self.seed,
                     "run_dir": str(self.run_dir) if self.run_dir else None}})))
        return path


# a pytree whose leaves are the params' arrays: jitted code takes the weights as arguments
# (gpsjax.evaluate.rollout_controllers), so one compiled program serves every policy of a config
jax.tree_util.register_dataclass(TrainedPolicy, data_fields=["params"],
                                 meta_fields=["history", "iteration", "seed", "rig_cfg", "task_cfg",
                                              "config", "run_dir"])


# ----------------------------------------------------------------------------- loading


def _manager(ckpt_dir: Path):
    import orbax.checkpoint as ocp

    return ocp.CheckpointManager(ckpt_dir.absolute(), options=ocp.CheckpointManagerOptions(create=False))


def run_config(run_dir) -> dict:
    """The config a run's checkpoints belong to (checkpoints/experiment_config.json).

    FileNotFoundError naming what is missing; IncompatibleCheckpoint if it is no such config.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"no run at {str(run_dir)!r}: the directory does not exist "
                                f"(python experiments/pour.py --out DIR makes one)")
    cfg_file = run_dir / "checkpoints" / CONFIG_FILE
    if not cfg_file.is_file():
        raise FileNotFoundError(f"{str(run_dir)!r} is not a run directory: it has no "
                                f"checkpoints/{CONFIG_FILE} (python experiments/pour.py --out DIR "
                                f"writes one)")
    try:
        config = upgrade_config(json.loads(cfg_file.read_text()))
        exp = config["experiment"]
        int(exp["seed"]), int(exp["seeds"]), config["rig"], config["task"]
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise IncompatibleCheckpoint(f"{cfg_file}: not a config of this gpsjax version "
                                     f"({type(e).__name__}: {e})") from None
    return config


def checkpoint_steps(run_dir) -> list[int]:
    """The iterations with a checkpoint in run_dir/checkpoints, ascending."""
    ckpt = Path(run_dir) / "checkpoints"
    return sorted(int(p.name) for p in ckpt.iterdir() if p.is_dir() and p.name.isdigit()) \
        if ckpt.is_dir() else []


def _made_by(run_dir: Path) -> str:
    """' (made by gpsjax X; this is Y)' from results.json's versions, where known."""
    try:
        v = json.loads((run_dir / "results.json").read_text())["versions"]
        made = v.get("gpsjax_git") or v.get("gpsjax")
    except (OSError, ValueError, KeyError, TypeError):
        return ""
    return f" (made by gpsjax {made}; this is {gpsjax.__version__})" if made else ""


def restore_state(run_dir, step: int) -> dict:
    """The raw GPS state of checkpoint `step`: a nested dict of arrays, leading seed axis [K, ...]
    (no target tree: nothing is built or compiled; saved over several devices, it comes back on
    this host's first device). IncompatibleCheckpoint if orbax cannot read it."""
    import orbax.checkpoint as ocp

    run_dir = Path(run_dir)
    mngr = _manager(run_dir / "checkpoints")
    try:
        # a run split over devices (gpsjax.sharding) restores on this host's first device
        one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        return mngr.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(fallback_sharding=one)))["state"]
    except Exception as e:  # orbax raises many kinds; all mean the same here
        raise IncompatibleCheckpoint(f"{run_dir}: checkpoint {step} could not be read"
                                     f"{_made_by(run_dir)}: {type(e).__name__}: {e}") from None
    finally:
        mngr.close()


def _net_shapes(network: str, dx: int, du: int, hidden_bias: bool) -> dict:
    """{"layer.kernel": shape, ...} of the network's parameters for input dx and output du
    (traced by jax.eval_shape: nothing is computed or compiled)."""
    z = jax.numpy.zeros
    module = PolicyParams(net={}, x_mean=z(dx), x_std=z(dx), u_mean=z(du), u_std=z(du),
                          hidden_bias=hidden_bias, network=network).module
    tree = jax.eval_shape(module.init, jax.ShapeDtypeStruct((2,), jax.numpy.uint32),
                          jax.ShapeDtypeStruct((dx,), jax.numpy.float64))["params"]
    return {f"{layer}.{name}": tuple(arrays[name].shape) for layer, arrays in tree.items()
            for name in sorted(arrays, key=lambda name: (name != "kernel", name))}  # kernels first


def _params_of(state: dict, k: int, n: int, where: str, network: str = "gated_relu") -> PolicyParams:
    """Seed k's PolicyParams of the network from a raw state dict, checking every array's shape."""
    norm_keys = numpy_policy.NORMALIZATION_KEYS
    try:
        p = state["params"]
        layers = p["net"]["params"]
        arrays = {f"{layer}.{name}": a for layer, d in layers.items() for name, a in d.items()}
        norm = {name: p[name] for name in norm_keys}
    except (KeyError, TypeError, AttributeError) as e:
        raise IncompatibleCheckpoint(f"{where}: the checkpoint has no policy where this version of "
                                     f"gpsjax keeps it (missing {e})") from None
    dx, du = OBS_DIM * n, np.shape(norm["u_mean"])[-1]
    hidden_bias = network != "gated_relu" or "hidden.bias" in arrays
    want = _net_shapes(network, dx, du, hidden_bias)
    missing = [name for name in want if name not in arrays]
    if missing:
        raise IncompatibleCheckpoint(f"{where}: the checkpoint has no {network} policy where this "
                                     f"version of gpsjax keeps it (missing {', '.join(missing)})")
    arrays = {**{name: arrays[name] for name in want}, **norm}
    want.update({name: (du if name.startswith("u_") else dx,) for name in norm_keys})
    for name, a in arrays.items():
        if np.ndim(a) < 1 or tuple(np.shape(a)[1:]) != want[name] or np.shape(a)[0] <= k:
            raise IncompatibleCheckpoint(f"{where}: params.{name} has shape {tuple(np.shape(a))}, "
                                         f"expected [seeds > {k}, {', '.join(map(str, want[name]))}] "
                                         f"for history n={n}")
    one = {name: jax.numpy.asarray(np.asarray(a)[k], jax.numpy.float64) for name, a in arrays.items()}
    net = {"params": {}}
    for name in want:
        if "." in name:
            layer, param = name.split(".")
            net["params"].setdefault(layer, {})[param] = one[name]
    return PolicyParams(net=net, x_mean=one["x_mean"], x_std=one["x_std"], u_mean=one["u_mean"],
                        u_std=one["u_std"], hidden_bias=hidden_bias, network=network)


def load_policy(run_dir, seed: int = 0, step: Optional[int] = None) -> TrainedPolicy:
    """The policy of `seed` (a seed of the run: seed .. seed + seeds - 1 of its config) at
    checkpoint `step` (an iteration; default the latest) of the run in run_dir.

    FileNotFoundError: no such run, or no checkpoint yet; ValueError: a seed or step the run
    does not have (the message lists those it has); IncompatibleCheckpoint: a config or
    checkpoint this version of gpsjax cannot read.
    """
    run_dir = Path(run_dir)
    config = run_config(run_dir)
    where = str(run_dir)
    try:
        rig_cfg, task_cfg = from_json(RigConfig, config["rig"]), from_json(TaskConfig, config["task"])
        history = int(config["gps"]["history"])
        network = str(config["gps"]["network"])  # run_config's upgrade_config fills it in
        if network not in NETWORKS:
            raise ValueError(f"gps.network={network!r}: this version knows {', '.join(NETWORKS)}")
    except (TypeError, ValueError, KeyError) as e:
        raise IncompatibleCheckpoint(f"{where}: its rig, task or policy config does not build in this "
                                     f"version of gpsjax{_made_by(run_dir)}: {e}") from None
    s0, K = int(config["experiment"]["seed"]), int(config["experiment"]["seeds"])
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not s0 <= seed < s0 + K:
        have = f"seed {s0}" if K == 1 else f"seeds {s0} .. {s0 + K - 1}"
        raise ValueError(f"seed={seed!r}: the run at {where} has {have}")
    steps = checkpoint_steps(run_dir)
    if not steps:
        raise FileNotFoundError(f"{where}: no checkpoint saved yet (the run stopped before its "
                                f"first iteration ended)")
    step = steps[-1] if step is None else step
    if step not in steps:
        raise ValueError(f"step={step!r}: the run at {where} has checkpoints of iterations "
                         f"{', '.join(map(str, steps))}")
    state = restore_state(run_dir, step)
    params = _params_of(state, seed - s0, history, f"{where}, checkpoint {step}", network)
    return TrainedPolicy(params=params, history=history, iteration=int(step), seed=int(seed),
                         rig_cfg=rig_cfg, task_cfg=task_cfg, config=config, run_dir=run_dir)
