"""The paper's experiment: GPS on the rig for many iterations, with results, figures and checkpoints.

The thin Python loop around the one jitted GPS iteration (``gpsjax.gps``): it
builds and validates the configs, compiles the programs (timed apart from the
run), rolls the iterations with a progress bar, checkpoints the GPS state with
orbax after every iteration, writes the results and draws the paper's Figure 3.

Library use (tests, notebooks)::

    results = run_experiment(RigConfig(), TaskConfig(), GPSConfig(), iterations=40,
                             out="runs/pour")

Command line: ``python experiments/pour.py --help`` (the typer app ``app``).

Seeds. ``seeds=K, seed=s`` runs K independent GPS runs in one program,
``jax.jit(jax.vmap(iteration))``, whose keys are ``PRNGKey(s), ...,
PRNGKey(s + K - 1)``: seed k of a K-seed run is the run with ``seed=s + k``.
The single-seed run goes through the same vmapped code with K = 1. With several
devices the seeds are split over them (``gpsjax.sharding``, ``devices``).

Outputs in ``out``:

- ``results.json`` (rewritten atomically after every iteration)::

    {"config": {"rig": {...}, "task": {...}, "gps": {...}, "experiment": {...}},
     "fills_g": [N] the training conditions,
     "iterations": [{"iteration": i, "errors_g": [N] (K = 1) or [K][N],
                     "mean_abs_error_g", "max_abs_error_g", "std_error_g", "cost",
                     "wall_s", "diagnostics": {...}}, ...],
     "converged_iteration": int | null (K = 1) or [K] of them,
     "summary": {...}, "generalization": {...} | null,
     "timing": {"compile_s", "run_s"}, "device": str, "devices_used": int,
     "versions": {...}, "status": "running" | "done" | "stopped",
     "stopped": null | {"iteration", "nonfinite", "seeds", "message"}}

  Strict JSON: a non-finite number is null, and each row carries "status" ("ok" or
  "nonfinite"), "nonfinite" (the names of the non-finite quantities, gpsjax.health)
  and "nonfinite_seeds". The file is rewritten after every iteration unless writing
  it would cost more than 5 % of the time since the last write (long runs), and
  always at the end.

  Iteration i is the noise-free policy rollout after i GPS iterations
  (numbered from 1; the initial PID controller has no row). errors_g are
  signed, poured - target (g). With K seeds the statistics of a row are over
  all K x N errors, ``cost`` is the mean over seeds of the mean pouring cost
  over conditions, and ``converged_iteration`` is a list with one entry per
  seed (the first i at which all of that seed's conditions are within
  10 g). ``summary`` adds what RESULTS.md reports (see :func:`summarize`);
  ``generalization`` the final policy on ``eval_fills`` fills drawn uniformly
  from [fill_min, fill_max] with a fixed seed (:data:`EVAL_FILL_SEED`), none
  a training condition. ``timing``: compile_s is the compile time of init,
  iteration and evaluation; run_s their run time (the compiled calls only,
  not the checkpoints and files); both summed over resumed sessions.
- ``errors.csv``: one line per iteration and seed: ``iteration, seed, e_0 .. e_{N-1}``
  (seed is the seed's value, s + k).
- ``fig3a_errors.png``, ``fig3b_mean_std.png`` (``gpsjax.plots``), at the end.
- ``checkpoints/``: an orbax ``CheckpointManager``: after every iteration the
  GPS state (leading seed axis) and the result rows so far;
  ``checkpoints/experiment_config.json`` the config it belongs to.
  ``resume=True`` continues from the latest checkpoint, and ends with the same
  results as an uninterrupted run (the state carries its keys). A checkpoint that
  fails to restore is reported by its path and moved to ``checkpoints_damaged/``;
  the run falls back to the newest intact one.
- ``run.lock``: held (flock) by the run writing to out, with its PID and host; see
  :class:`RunLock`. Removed at the end.

Health: an iteration whose health check (gpsjax.health) finds NaN or inf stops the
run with :class:`NonFiniteError` before it is checkpointed (``stop_on_nonfinite``;
the CLI's ``--keep-going`` turns that off).
"""

from __future__ import annotations

import csv
import dataclasses
import fcntl
import functools
import io
import json
import math
import os
import shutil
import socket
import tempfile
import time
from importlib import metadata
from pathlib import Path
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
import typer

import gpsjax  # noqa: F401  (float64)
from gpsjax import health
from gpsjax import sharding as sh
from gpsjax.config import RigConfig, TaskConfig, check_compatible
from gpsjax.control.cost import make_pouring_cost
from gpsjax.gps import GPSConfig, make_gps
from gpsjax.rig.rig import make_rig, rollout

TOLERANCE_G = 10.0  # the paper's +-10 g
EVAL_FILL_SEED = 20160516  # the generalization fills (numpy default_rng)
EVAL_KEY_SEED = 7  # the generalization rollouts' key, folded with each run's seed
CONFIG_FILE = "experiment_config.json"
LOCK_FILE = "run.lock"  # in out: held (flock) by the run writing there, with its PID and host
DAMAGED_DIR = "checkpoints_damaged"  # in out: checkpoints that failed to restore, moved aside
MAX_SEED = 2**32 - 1  # seed + seeds - 1 at most: fold_in (the evaluation keys) takes 32-bit data
MAX_ITERATIONS = 10_000
MAX_EVAL_FILLS = 100_000
# The parts of the config a checkpoint must match to be resumed.
RESUME_KEYS = ("rig", "task", "gps", "seeds", "seed")


# ----------------------------------------------------------------------------- configs


def config_to_json(cfg) -> dict:
    """A frozen config dataclass (nested ones included) as plain JSON types."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


class _Section(dict):
    """The changes to one nested config section (a plain dict is a JSON value)."""


def _set_path(changes: dict, cfg, path: list[str], value, item: str) -> None:
    """Record value at the dotted path in the nested dict `changes`, checking the path
    against cfg's fields and coercing value to the field's current type."""
    name = path[0]
    fields = {f.name for f in dataclasses.fields(cfg)}
    if name not in fields:
        raise ValueError(f"--set {item!r}: {type(cfg).__name__} has no field {name!r} "
                         f"(fields: {', '.join(sorted(fields))})")
    cur = getattr(cfg, name)
    if len(path) > 1:
        if not dataclasses.is_dataclass(cur):
            raise ValueError(f"--set {item!r}: {type(cfg).__name__}.{name} is not a config section")
        _set_path(changes.setdefault(name, _Section()), cur, path[1:], value, item)
        return
    if dataclasses.is_dataclass(cur):
        raise ValueError(f"--set {item!r}: {type(cfg).__name__}.{name} is a section: set one of its fields")
    if isinstance(cur, bool):
        # JSON's true/false, or Python's True/False; anything else (0, "no") is refused
        if isinstance(value, str) and value.strip().lower() in ("true", "false"):
            value = value.strip().lower() == "true"
        if not isinstance(value, bool):
            raise ValueError(f"--set {item!r}: {type(cfg).__name__}.{name} is a boolean: "
                             f"give true or false, got {value!r}")
    elif isinstance(cur, tuple) and isinstance(value, list):
        value = tuple(value)
    elif isinstance(cur, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    changes[name] = value


def _replaced(cfg, changes: dict):
    """cfg with the nested changes applied, each config built (and validated) once."""
    kw = {k: _replaced(getattr(cfg, k), v) if isinstance(v, _Section) else v for k, v in changes.items()}
    return dataclasses.replace(cfg, **kw) if kw else cfg


def apply_overrides(rig_cfg: RigConfig, task_cfg: TaskConfig, gps_cfg: GPSConfig, overrides=()):
    """Apply ``section.field[.field]=VALUE`` strings (section: rig, task or gps; VALUE
    parsed as JSON, else taken as a string) -> (rig_cfg, task_cfg, gps_cfg).

    All overrides are applied before the configs validate, so fields that constrain each
    other (gps.initial_rollouts and gps.policy_rollouts) can be changed in any order.
    Raises ValueError naming the bad override, or the bad value the configs reject.
    """
    cfgs = {"rig": rig_cfg, "task": task_cfg, "gps": gps_cfg}
    changes = {k: _Section() for k in cfgs}
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected SECTION.FIELD=VALUE")
        key, raw = item.split("=", 1)
        path = key.strip().split(".")
        if path[0] not in cfgs or len(path) < 2:
            raise ValueError(f"--set {item!r}: the key must start with rig., task. or gps.")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        _set_path(changes[path[0]], cfgs[path[0]], path[1:], value, item)
    out = {}
    for k, cfg in cfgs.items():
        try:
            out[k] = _replaced(cfg, changes[k])
        except (ValueError, TypeError) as e:
            mine = [i for i in overrides if i.split("=", 1)[0].strip().startswith(k + ".")]
            # the override(s) whose field the error names; all of the section's if none does
            named = [i for i in mine if _names_field(str(e), i.split("=", 1)[0].strip().split(".")[-1])]
            given = " ".join(repr(i) for i in (named or mine))
            raise ValueError(f"--set {given}: {e}") from None
    return out["rig"], out["task"], out["gps"]


def _names_field(msg: str, field: str) -> bool:
    """Whether a config's error message names field (as "field=", "Cls.field" or "field must")."""
    import re

    return re.search(rf"(^|[\s.']){re.escape(field)}(=|\s|'|$)", msg) is not None


def validate(rig_cfg: RigConfig, task_cfg: TaskConfig, gps_cfg: GPSConfig, *, iterations: int = 1,
             seeds: int = 1, seed: int = 0, eval_fills: int = 0) -> None:
    """Every check that can fail before anything is compiled or written; raises ValueError."""
    for name, v, low, high in (("iterations", iterations, 1, MAX_ITERATIONS), ("seeds", seeds, 1, None),
                               ("seed", seed, 0, MAX_SEED), ("eval_fills", eval_fills, 0, MAX_EVAL_FILLS)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
            raise ValueError(f"{name}={v!r}: must be an integer >= {low}")
        if high is not None and v > high:
            raise ValueError(f"{name}={v!r}: must be at most {high}"
                             + (" (the PRNG's seed range: 32 bits)" if name == "seed" else ""))
    if seed + seeds - 1 > MAX_SEED:
        raise ValueError(f"seed={seed!r}: the last seed, seed + seeds - 1 = {seed + seeds - 1}, must be "
                         f"at most {MAX_SEED} (the PRNG's seed range: 32 bits)")
    for cfg, cls in ((rig_cfg, RigConfig), (task_cfg, TaskConfig), (gps_cfg, GPSConfig)):
        if not isinstance(cfg, cls):
            raise ValueError(f"expected a {cls.__name__}, got {type(cfg).__name__}")
    if gps_cfg.history != task_cfg.history:
        raise ValueError(f"history: the task's n={task_cfg.history!r} and the algorithm's "
                         f"n={gps_cfg.history!r} differ")
    check_compatible(rig_cfg, task_cfg)
    make_pouring_cost(gps_cfg.cost, task_cfg.horizon)
    check_memory(rig_cfg, task_cfg, gps_cfg, seeds=seeds, eval_fills=eval_fills)


def memory_estimate(task_cfg: TaskConfig, gps_cfg: GPSConfig, seeds: int = 1, eval_fills: int = 0) -> int:
    """A lower bound (bytes) of what one iteration holds at once: the rollout buffer, the
    dynamics fit's transition points and its [D, D] covariances per timestep and
    component (D = 2 dx + du), the fitted model, and the evaluation rollouts; float64,
    every condition and seed at once (they are vmapped)."""
    n, T, N = task_cfg.history, task_cfg.horizon, task_cfg.num_conditions
    M, K = gps_cfg.max_rollouts, gps_cfg.dynamics.num_components
    dx, du = 4 * n, 1
    D = 2 * dx + du
    per_condition = (M * (T + 1) * dx + M * T * du  # the buffer
                     + M * T * D + T * D * D + K * D * D  # the fit
                     + T * dx * (2 * dx + du))  # F, Sigma
    return 8 * seeds * (N * per_condition + eval_fills * (T + 1) * dx)


def _memory_available() -> Optional[int]:
    """Bytes of the first device (its allocator's limit), or of the host for a CPU; None if unknown."""
    try:
        d = jax.devices()[0]
        if d.platform != "cpu":
            stats = d.memory_stats() or {}
            if stats.get("bytes_limit"):
                return int(stats["bytes_limit"]) * len(jax.devices())
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError, RuntimeError):
        return None


def check_memory(rig_cfg: RigConfig, task_cfg: TaskConfig, gps_cfg: GPSConfig, *, seeds: int = 1,
                 eval_fills: int = 0) -> None:
    """ValueError naming history and horizon when the run cannot fit in memory."""
    need = memory_estimate(task_cfg, gps_cfg, seeds, eval_fills)
    have = _memory_available()
    if have is not None and need > have:
        short = memory_estimate(dataclasses.replace(task_cfg, history=1), gps_cfg, seeds, eval_fills)
        head = (f"horizon={task_cfg.horizon!r}: with history={task_cfg.history}" if short > have else
                f"history={task_cfg.history!r}: with horizon={task_cfg.horizon}")
        raise ValueError(f"{head}, "
                         f"{task_cfg.num_conditions} conditions, {gps_cfg.max_rollouts} rollouts kept "
                         f"and {seeds} seed(s) the run needs at least {need / 2**30:.3g} GiB "
                         f"(the dynamics fit's covariances grow as (8 n + 1)^2 per timestep); "
                         f"this machine has {have / 2**30:.3g} GiB")


def check_out(out) -> Path:
    """out as a Path; ValueError when it is a file, or cannot be made or written."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out={str(out)!r}: is a file, not a folder")
    p = out.absolute()
    while not p.exists():
        p = p.parent
    if not p.is_dir():
        raise ValueError(f"out={str(out)!r}: cannot be made: {str(p)!r} is a file")
    if not os.access(p, os.W_OK | os.X_OK):
        raise ValueError(f"out={str(out)!r}: {str(p)!r} is not writable")
    for sub in ("checkpoints", "results.json", "errors.csv", LOCK_FILE):
        q = out / sub
        if q.exists() and (q.is_dir() != (sub == "checkpoints")):
            raise ValueError(f"out={str(out)!r}: {str(q)!r} is a {'folder' if q.is_dir() else 'file'}")
    return out


def experiment_config(rig_cfg, task_cfg, gps_cfg, *, iterations, seeds, seed, eval_fills) -> dict:
    """The "config" entry of results.json."""
    return {"rig": config_to_json(rig_cfg), "task": config_to_json(task_cfg),
            "gps": config_to_json(gps_cfg),
            "experiment": {"iterations": iterations, "seeds": seeds, "seed": seed,
                           "eval_fills": eval_fills, "tolerance_g": TOLERANCE_G,
                           "eval_fill_seed": EVAL_FILL_SEED, "eval_key_seed": EVAL_KEY_SEED}}


def _resume_view(config: dict) -> dict:
    exp = config["experiment"]
    return {"rig": config["rig"], "task": config["task"], "gps": config["gps"],
            "seeds": exp["seeds"], "seed": exp["seed"]}


def seed_keys(seed: int, seeds: int) -> jax.Array:
    """[seeds, 2] keys PRNGKey(seed + k): seed k of a K-seed run is the run with seed + k."""
    return jnp.stack([jax.random.PRNGKey(seed + k) for k in range(seeds)])


def eval_fill_values(task_cfg: TaskConfig, count: int) -> np.ndarray:
    """count: fills drawn uniformly from [fill_min_g, fill_max_g] with EVAL_FILL_SEED,
    redrawn where one comes within 1e-6 g of a training condition -> [count]."""
    rng = np.random.default_rng(EVAL_FILL_SEED)
    lo, hi = task_cfg.fill_min_g, task_cfg.fill_max_g
    fills = rng.uniform(lo, hi, count)
    if hi > lo:
        train = task_cfg.fills
        for i in range(count):
            while np.min(np.abs(fills[i] - train)) < 1e-6:
                fills[i] = rng.uniform(lo, hi)
    return fills


# ----------------------------------------------------------------------------- programs


@dataclasses.dataclass(frozen=True)
class Programs:
    """The compiled programs of one configuration and seed count K.

    init(keys: [K, 2] of seed_keys) -> GPSState [K, ...]; iteration(state) -> (state,
    metrics [K, ...]); evaluate(E) -> the compiled (params [K, ...], fills: [E],
    keys: [K, 2]) -> errors [K, E], compiled on first use per E. state_shape: the
    GPSState's ShapeDtypeStructs, with their shardings (to restore checkpoints);
    compile_s: init + iteration. mesh: the seeds' `gpsjax.sharding` mesh, or None on
    one device; call :meth:`place` on inputs made outside these programs (keys).
    """

    init: Any
    iteration: Any
    evaluate_fn: Any
    state_shape: Any
    compile_s: float
    mesh: Any = None
    _evaluate: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)

    def place(self, tree):
        """tree ([K, ...] leaves) laid out as the programs expect: over the mesh, if any."""
        return tree if self.mesh is None else sh.shard_states(tree, self.mesh)

    def evaluate(self, E: int):
        """-> (compiled evaluation for E fills, its compile time (0 when cached))."""
        if E in self._evaluate:
            return self._evaluate[E], 0.0
        K = jax.tree.leaves(self.state_shape)[0].shape[0]
        key = self.state_shape.key
        fn = jax.vmap(self.evaluate_fn, in_axes=(0, None, 0))
        if self.mesh is None:
            jitted = jax.jit(fn)
        else:  # the fills whole on every device, params, keys and errors split by seed
            split, whole = sh.seeds_sharding(self.mesh), sh.NamedSharding(self.mesh, sh.P())
            jitted = jax.jit(fn, in_shardings=(split, whole, split), out_shardings=split)
        c, t = _compiled(jitted, self.state_shape.params,
                         jax.ShapeDtypeStruct((E,), jnp.float64),
                         _sds((K,) + key.shape[1:], key.dtype, self.mesh))
        self._evaluate[E] = c
        return c, t


def _sds(shape, dtype, mesh):
    """A ShapeDtypeStruct, split over the mesh's seeds axis when there is a mesh."""
    return jax.ShapeDtypeStruct(shape, dtype, sharding=None if mesh is None else sh.seeds_sharding(mesh))


def _compiled(jitted, *args):
    """AOT-compile the jitted function for args (arrays or ShapeDtypeStructs) -> (compiled, seconds)."""
    t0 = time.perf_counter()
    c = jitted.lower(*args).compile()
    return c, time.perf_counter() - t0


def seed_devices(seeds: int, devices: Optional[int] = None) -> int:
    """How many devices a run of `seeds` seeds spreads them over: `devices` (it must divide
    seeds and be at most len(jax.devices())), or by default the most devices that divide
    seeds (1 for a single seed). ValueError naming the bad value."""
    available = len(jax.devices())
    if devices is None:
        return max(d for d in range(1, available + 1) if seeds % d == 0)
    if isinstance(devices, bool) or not isinstance(devices, (int, np.integer)) or devices < 1:
        raise ValueError(f"devices={devices!r}: must be an integer >= 1")
    if devices > available:
        raise ValueError(f"devices={devices}: JAX sees only {available} device(s) "
                         f"({jax.devices()[0].platform})")
    if seeds % devices:
        raise ValueError(f"devices={devices}: must divide seeds={seeds} (each device runs "
                         f"seeds / devices of them)")
    return int(devices)


def build_programs(rig_cfg: RigConfig, task_cfg: TaskConfig, gps_cfg: GPSConfig, seeds: int,
                   devices: Optional[int] = None) -> Programs:
    """Compile init and iteration of make_gps, vmapped over `seeds`, on `devices` devices
    (:func:`seed_devices`; the seeds split over a `gpsjax.sharding` mesh of the first ones
    when more than 1); cached by the (frozen, hashable) configs, the seed count and the
    device count, so every run of a process with them reuses the programs."""
    validate(rig_cfg, task_cfg, gps_cfg, seeds=seeds)
    return _build_programs(rig_cfg, task_cfg, gps_cfg, int(seeds), seed_devices(seeds, devices))


@functools.lru_cache(maxsize=8)
def _gps_functions(rig_cfg, task_cfg, gps_cfg, seeds: int, devices: int):
    """(mesh, traced vmapped init, jitted vmapped iteration, evaluate, keys' and state's
    ShapeDtypeStructs): nothing compiled."""
    mesh = sh.seed_mesh(jax.devices()[:devices]) if devices > 1 else None
    rig = make_rig(rig_cfg, task_cfg)
    init, iteration, evaluate = make_gps(
        gps_cfg, lambda p, c, f, k: rollout(rig, p, c, f, k), task_cfg.fills,
        T=task_cfg.horizon, dt=task_cfg.dt, max_velocity=rig_cfg.max_velocity, du=1)
    k = jax.eval_shape(lambda: jax.random.PRNGKey(0))
    keys = _sds((seeds,) + k.shape, k.dtype, mesh)

    def gps_init(key):  # the key only: lam and eta start at their config values
        return init(key)

    if mesh is None:
        vinit, viter = jax.jit(jax.vmap(gps_init)), jax.jit(jax.vmap(iteration))
    else:  # shard_map: every device runs the vmapped program on its own seeds
        vinit = sh.sharded_init(gps_init, mesh).jitted
        viter = sh.sharded_iteration(iteration, mesh).jitted
    vinit = vinit.trace(keys)  # traced once: its output is the state's shape, its .lower() the program
    state_shape = jax.tree.map(lambda a: _sds(a.shape, a.dtype, mesh), vinit.out_info)
    return mesh, vinit, viter, evaluate, keys, state_shape


def state_shape(rig_cfg: RigConfig, task_cfg: TaskConfig, gps_cfg: GPSConfig, seeds: int,
                devices: Optional[int] = None):
    """The GPSState's ShapeDtypeStructs (with their shardings) of a run, without compiling:
    what a checkpoint must restore to."""
    return _gps_functions(rig_cfg, task_cfg, gps_cfg, int(seeds), seed_devices(seeds, devices))[-1]


@functools.lru_cache(maxsize=8)
def _build_programs(rig_cfg, task_cfg, gps_cfg, seeds: int, devices: int) -> Programs:
    mesh, vinit, viter, evaluate, keys, state_shape = _gps_functions(rig_cfg, task_cfg, gps_cfg,
                                                                     seeds, devices)
    t0 = time.perf_counter()
    init_c = vinit.lower().compile()
    t_init = time.perf_counter() - t0
    iter_c, t_iter = _compiled(viter, state_shape)
    return Programs(init=init_c, iteration=iter_c, evaluate_fn=evaluate, state_shape=state_shape,
                    compile_s=t_init + t_iter, mesh=mesh)


# ----------------------------------------------------------------------------- results


def finite_or_none(x):
    """x with every non-finite float (NaN, inf; nested in lists, tuples and dicts) as None:
    results.json is strict JSON."""
    if isinstance(x, dict):
        return {k: finite_or_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite_or_none(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


# diagnostics reduced over seeds and conditions by their worst value, not their mean
_WORST = {"ilqg_status": "ilqg_status_max", "dynamics_status": "dynamics_status_max",
          "policy_fit_status": "policy_fit_status_max"}


def robustness(eval_errors, tolerance: float = TOLERANCE_G) -> dict:
    """Per seed, the held policy's errors on the eval draws: eval_errors [K, N, D] (g) ->
    lists of K: mean_abs_error_g, p90_abs_error_g (90th percentile of |error| over the
    N D rollouts), max_abs_error_g, within_tolerance (the fraction within +-tolerance),
    converged (every draw of every condition within it); and per_condition_mean_abs_g
    [K][N]. NaN rollouts count as outside the tolerance (and make the statistics NaN)."""
    a = np.abs(np.asarray(eval_errors, np.float64))
    K = a.shape[0]
    flat = a.reshape(K, -1)
    with np.errstate(invalid="ignore"):
        inside = np.where(np.isfinite(flat), flat <= tolerance, False)
        return {"mean_abs_error_g": flat.mean(1).tolist(),
                "p90_abs_error_g": np.percentile(flat, 90, axis=1).tolist(),
                "max_abs_error_g": flat.max(1).tolist(),
                "within_tolerance": inside.mean(1).tolist(),
                "converged": inside.all(1).tolist(),
                "per_condition_mean_abs_g": a.mean(2).tolist()}


def iteration_row(i: int, metrics: dict, wall_s: float, seed: int = 0) -> dict:
    """One entry of results["iterations"] from the [K, ...] metrics of iteration i.

    Non-finite numbers are None (null); "status" is "ok" or "nonfinite", "nonfinite"
    the names of the non-finite quantities (gpsjax.health, in the order the iteration
    computes them) and "nonfinite_seeds" the seeds' values (seed + k) that hold them.
    """
    e = np.asarray(metrics["errors_g"], np.float64)  # [K, N]
    K = e.shape[0]
    ev = np.asarray(metrics["eval_errors_g"], np.float64)  # [K, N, D]
    mask = np.asarray(metrics.get("nonfinite", np.zeros(K, np.int32))).reshape(K)
    bad = health.names(int(np.bitwise_or.reduce(mask)))
    with np.errstate(invalid="ignore"):
        row = {
            "iteration": int(i),
            "errors_g": (e[0] if K == 1 else e).tolist(),
            "mean_abs_error_g": float(np.mean(np.abs(e))),
            "max_abs_error_g": float(np.max(np.abs(e))),
            "std_error_g": float(np.std(e)),
            "cost": float(np.mean(metrics["cost"])),
            # the held policy on the run's D fixed scale-delay draws per condition
            "eval_errors_g": (ev[0] if K == 1 else ev).tolist(),
            "eval": robustness(ev),
            "wall_s": float(wall_s),
            "status": "nonfinite" if bad else "ok",
            "nonfinite": bad,
            "nonfinite_seeds": [seed + k for k in range(K) if mask[k]],
            # every other metric of the iteration, as its mean over seeds and conditions
            # (the statuses: the worst; nonfinite: the union of the seeds' masks)
            "diagnostics": {
                _WORST.get(k, k): (int(np.max(v)) if k in _WORST else
                                   int(np.bitwise_or.reduce(np.asarray(v).reshape(-1))) if k == "nonfinite"
                                   else float(np.mean(v)))
                for k, v in sorted(metrics.items())
                if k not in ("errors_g", "cost", "eval_errors_g", "candidate_eval_errors_g")
            },
        }
    return finite_or_none(row)


def errors_array(results: dict) -> np.ndarray:
    """The errors of every iteration as [I, K, N] (K = 1 for a single-seed run)."""
    e = np.asarray([r["errors_g"] for r in results["iterations"]], np.float64)  # null -> NaN
    return e[:, None, :] if e.ndim == 2 else e


def _first(mask: np.ndarray, its: np.ndarray):
    """First iteration where mask: [I] holds, or None."""
    return int(its[np.argmax(mask)]) if mask.any() else None


def _first_staying(mask: np.ndarray, its: np.ndarray):
    """First iteration from which mask: [I] holds to the end, or None."""
    if not mask.size or not mask[-1]:
        return None
    bad = np.nonzero(~mask)[0]
    return int(its[bad[-1] + 1]) if bad.size else int(its[0])


def summarize(results: dict, tolerance: float = TOLERANCE_G, by: int = 33) -> dict:
    """What RESULTS.md reports, per seed (lists of K; scalars when K = 1):

    converged_iteration: the first iteration with every |error| <= tolerance;
    converged_stays_iteration: the first from which that holds to the last iteration;
    std_below_tol_iteration / std_below_tol_stays_iteration: the same for the std over
    conditions < tolerance; final_mean_abs_error_g, final_max_abs_error_g; and
    seeds_converged_by: how many seeds converged at iteration `by` (33, the paper's) or earlier.
    """
    e = errors_array(results)  # [I, K, N] (NaN where a row holds null)
    its = np.asarray([r["iteration"] for r in results["iterations"]])
    K = e.shape[1] if e.size else results["config"]["experiment"]["seeds"]
    ok = np.all(np.abs(e) <= tolerance, axis=-1)  # [I, K]
    std_ok = np.std(e, axis=-1) < tolerance
    per = {
        "converged_iteration": [_first(ok[:, k], its) for k in range(K)],
        "converged_stays_iteration": [_first_staying(ok[:, k], its) for k in range(K)],
        "std_below_tol_iteration": [_first(std_ok[:, k], its) for k in range(K)],
        "std_below_tol_stays_iteration": [_first_staying(std_ok[:, k], its) for k in range(K)],
        "final_mean_abs_error_g": [float(np.mean(np.abs(e[-1, k]))) if e.size else None for k in range(K)],
        "final_max_abs_error_g": [float(np.max(np.abs(e[-1, k]))) if e.size else None for k in range(K)],
    }
    rows = [r for r in results["iterations"] if r.get("eval")]
    if rows:  # robustness on the eval draws: the first iteration from which every draw of
        # every condition stays within the tolerance, and the final policy's statistics
        conv = np.asarray([[bool(c) for c in r["eval"]["converged"]] for r in rows])  # [I, K]
        its_e = np.asarray([r["iteration"] for r in rows])
        per["eval_converged_iteration"] = [_first(conv[:, k], its_e) for k in range(K)]
        per["eval_converged_stays_iteration"] = [_first_staying(conv[:, k], its_e) for k in range(K)]
        for key in ("mean_abs_error_g", "p90_abs_error_g", "max_abs_error_g", "within_tolerance"):
            per["final_eval_" + key] = rows[-1]["eval"][key]
    out = {k: (v[0] if K == 1 else v) for k, v in per.items()}
    out["tolerance_g"] = tolerance
    out["seeds_converged_by"] = {"iteration": by, "seeds": sum(
        c is not None and c <= by for c in per["converged_iteration"]), "of": K}
    return finite_or_none(out)


def versions() -> dict:
    out = {}
    for key, dist in (("jax", "jax"), ("jaxlib", "jaxlib"), ("flax", "flax"), ("optax", "optax"),
                      ("orbax", "orbax-checkpoint"), ("mujoco", "mujoco"), ("mjx", "mujoco-mjx"),
                      ("numpy", "numpy"), ("gpsjax", "gpsjax")):
        try:
            out[key] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[key] = gpsjax.__version__ if key == "gpsjax" else None
    out["gpsjax_git"] = _git_commit()
    return out


def _git_commit() -> Optional[str]:
    """The source tree's commit (+ "-dirty" with uncommitted changes), or None outside git."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=root, capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "gpsjax"],
                               cwd=root, capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("-dirty" if dirty else "")


def default_cache_dir() -> Path:
    """Where the CLI keeps JAX's persistent compilation cache: $XDG_CACHE_HOME/gpsjax/jax
    (~/.cache/gpsjax/jax by default)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "gpsjax" / "jax"


def use_compilation_cache(path) -> Optional[str]:
    """Turn JAX's persistent compilation cache on in `path` (None: leave JAX's setting as it
    is), so a second run of a configuration loads its programs instead of compiling them.
    Returns the cache folder in use (None when off); results.json records it."""
    if path is not None:
        path = Path(path).expanduser()
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ValueError(f"cache_dir={str(path)!r}: cannot be created ({e})") from None
        jax.config.update("jax_compilation_cache_dir", str(path))
        # every program of a run is worth keeping: the iteration compiles in seconds
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return jax.config.jax_compilation_cache_dir


def device() -> str:
    """The device the programs run on, e.g. "cpu (1 device)", "NVIDIA H100 ... (gpu, 1 device)"."""
    d = jax.devices()
    kind, plat = d[0].device_kind, d[0].platform
    where = "" if kind.lower() == plat else f"{plat}, "
    return f"{kind} ({where}{len(d)} device{'s' if len(d) > 1 else ''})"


def _atomic_write(path: Path, data: bytes) -> None:
    """Write to a temporary file beside path, then os.replace: never a half-written file."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: Path, obj) -> None:
    """obj as strict JSON (non-finite numbers as null) written atomically."""
    _atomic_write(Path(path), (json.dumps(finite_or_none(obj), indent=1, allow_nan=False) + "\n").encode())


def errors_csv(results: dict) -> str:
    """iteration, seed, e_0 .. e_{N-1} (the single rollouts), then the eval draws' mean,
    90th percentile and max |error|, fraction within the tolerance and converged (0/1):
    one line per iteration and seed."""
    seed0 = results["config"]["experiment"]["seed"]
    e = errors_array(results)
    N = len(results["fills_g"])
    stats = ("mean_abs_error_g", "p90_abs_error_g", "max_abs_error_g", "within_tolerance", "converged")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["iteration", "seed"] + [f"e_{c}" for c in range(N)] + [f"eval_{k}" for k in stats])
    for r, ei in zip(results["iterations"], e):
        for k, ek in enumerate(ei):
            ev = [r["eval"][q][k] if r.get("eval") else None for q in stats]
            ev = [repr(float(x)) if x is not None else "nan" for x in ev]
            w.writerow([r["iteration"], seed0 + k] + [repr(float(x)) for x in ek] + ev)
    return buf.getvalue()


def write_outputs(out: Path, results: dict) -> None:
    write_json(out / "results.json", results)
    _atomic_write(out / "errors.csv", errors_csv(results).encode())


# ----------------------------------------------------------------------------- checkpoints


def _manager(ckpt_dir: Path, max_to_keep: int):
    import orbax.checkpoint as ocp

    return ocp.CheckpointManager(
        ckpt_dir.absolute(), options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True))


def _save(mngr, step: int, state, history: dict) -> None:
    import orbax.checkpoint as ocp

    mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                            history=ocp.args.JsonSave(history)))


def _restore(mngr, step: int, state_shape):
    import orbax.checkpoint as ocp

    r = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(state_shape),
                                                   history=ocp.args.JsonRestore()))
    return r["state"], r["history"]


def checkpoint_steps(ckpt: Path) -> list[int]:
    """The iterations with a (finished) checkpoint in ckpt, ascending."""
    return sorted(int(p.name) for p in ckpt.iterdir() if p.is_dir() and p.name.isdigit()) \
        if ckpt.is_dir() else []


def _check_resumable(out: Path, config: dict, iterations: int, resume: bool) -> list[int]:
    """The checkpointed iterations to try resuming from, newest first ([]: start afresh);
    raises ValueError when the checkpoints belong to another config, or exist without
    resume. A config file without checkpoints (a run that stopped before its first)
    does not count."""
    ckpt = out / "checkpoints"
    cfg_file = ckpt / CONFIG_FILE
    steps = checkpoint_steps(ckpt)
    if not steps:
        return []
    if not resume:
        raise ValueError(f"out={str(out)!r} already holds checkpoints of a run: pass --resume to "
                         f"continue it, --overwrite to start afresh, or another --out")
    if cfg_file.exists():
        try:
            have = _resume_view(json.loads(cfg_file.read_text()))
        except (ValueError, KeyError, TypeError, UnicodeDecodeError) as e:
            raise ValueError(f"resume: {str(cfg_file)!r}, the config the checkpoints belong to, is "
                             f"damaged ({type(e).__name__}: {e}); restore it from results.json's "
                             f"\"config\", or pass --overwrite to start afresh") from None
        want = _resume_view(config)
        if want != have:
            diffs = _diff(have, want)
            raise ValueError(f"resume: the checkpoints in {str(ckpt)!r} were made with another "
                             f"config; differences (checkpoint -> now): {'; '.join(diffs[:8])}")
    if steps[-1] > iterations:
        raise ValueError(f"iterations={iterations}: the latest checkpoint is already at iteration "
                         f"{steps[-1]}")
    return steps[::-1]


def _restore_intact(ckpt: Path, steps: list[int], state_shape, log) -> tuple:
    """Restore the newest checkpoint of steps (newest first) that restores whole ->
    (step, state, history, damaged: [(step, path, why)]). Each one that fails is
    reported through log by its path; ValueError when none restores."""
    damaged = []
    mngr = _manager(ckpt, 1000)
    try:
        for step in steps:
            path = ckpt / str(step)
            try:
                state, hist = _restore(mngr, step, state_shape)
                rows, timing = hist["rows"], hist["timing"]
                if len(rows) != step or [r["iteration"] for r in rows] != list(range(1, step + 1)) \
                        or not {"compile_s", "run_s"} <= set(timing):
                    raise ValueError(f"its history holds {len(rows)} rows, not iterations 1..{step}")
            except Exception as e:  # orbax and tensorstore raise many kinds
                why = f"{type(e).__name__}: {str(e).strip().splitlines()[0][:300] if str(e).strip() else ''}"
                damaged.append((step, path, why))
                log(f"resume: the checkpoint {str(path)!r} fails to restore ({why})")
                continue
            if damaged:
                log(f"resume: falling back to the newest intact checkpoint, iteration {step} "
                    f"({str(path)!r}); the damaged one(s) go to {str(ckpt.parent / DAMAGED_DIR)!r}")
            return step, state, hist, damaged
    finally:
        mngr.close()
    raise ValueError(f"resume: no checkpoint in {str(ckpt)!r} restores: "
                     + "; ".join(f"{p}: {w}" for _, p, w in damaged)
                     + "; pass --overwrite to start afresh")


def _move_damaged(out: Path, damaged) -> None:
    """Move the damaged checkpoints out of the manager's way, to out/checkpoints_damaged/."""
    if not damaged:
        return
    dest = out / DAMAGED_DIR
    dest.mkdir(exist_ok=True)
    for step, path, _ in damaged:
        target = dest / str(step)
        k = 1
        while target.exists():
            target, k = dest / f"{step}.{k}", k + 1
        if path.exists():
            os.replace(path, target)


class RunLock:
    """The lock on out for the whole run: out/run.lock, flock'ed (the kernel drops the
    lock when the process dies, however it dies) and holding the holder's PID and host.

    acquire() raises ValueError when another live run holds it, or when a lock left by a
    process on another host cannot be checked (with the command to clear it); it takes
    over a stale lock of a dead process on this host and returns a note saying so.
    """

    def __init__(self, out: Path):
        self.path = Path(out) / LOCK_FILE
        self.fd = None

    @staticmethod
    def _read(path_or_fd) -> dict:
        try:
            if isinstance(path_or_fd, int):
                os.lseek(path_or_fd, 0, 0)
                text = os.read(path_or_fd, 65536).decode()
            else:
                text = Path(path_or_fd).read_text()
            info = json.loads(text)
            return info if isinstance(info, dict) else {}
        except (OSError, ValueError):
            return {}

    def acquire(self) -> Optional[str]:
        host, pid = socket.gethostname(), os.getpid()
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                info = self._read(fd)
                os.close(fd)
                who = (f"process {info.get('pid')} on {info.get('host')} (started {info.get('started')})"
                       if info else "another process")
                raise ValueError(f"out={str(self.path.parent)!r} is in use: {str(self.path)!r} is held "
                                 f"by {who}. Wait for that run to end, or pass another --out") from None
            try:  # the file may have been removed by its last holder before our flock
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        old = self._read(fd)
        note = None
        if old:
            if old.get("host") != host:
                fcntl.flock(fd, fcntl.LOCK_UN)
                os.close(fd)
                raise ValueError(
                    f"out={str(self.path.parent)!r}: {str(self.path)!r} was left by process "
                    f"{old.get('pid')} on host {old.get('host')!r} (started {old.get('started')}), "
                    f"which this host ({host}) cannot check. If no run uses that folder any more, "
                    f"clear the lock with: rm {str(self.path)!r}")
            note = (f"note: {str(self.path)!r} was left by process {old.get('pid')} on {host} "
                    f"(started {old.get('started')}), which no longer holds it (killed?): a stale "
                    f"lock, taken over")
        info = {"pid": pid, "host": host, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        os.fsync(fd)
        self.fd = fd
        return note

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            if os.stat(self.path).st_ino == os.fstat(self.fd).st_ino:
                os.unlink(self.path)
        except FileNotFoundError:
            pass
        fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)
        self.fd = None


class NonFiniteError(RuntimeError):
    """The health check found non-finite values in an iteration (see gpsjax.health).

    iteration: the bad iteration; nonfinite: the quantities' names, the first where the
    NaN entered; seeds: the seed values affected; checkpoint: the latest checkpointed
    iteration (the state before the bad one), or None."""

    def __init__(self, message, iteration, nonfinite, seeds, checkpoint):
        super().__init__(message)
        self.iteration, self.nonfinite, self.seeds, self.checkpoint = iteration, nonfinite, seeds, checkpoint


def _stale_temporaries(out: Path) -> list[Path]:
    """The temporary files of _atomic_write left by a killed run."""
    return [p for d in (out, out / "checkpoints") if d.is_dir() for p in d.iterdir()
            if p.is_file() and p.name.startswith(".") and p.name.endswith(".tmp")]


def _diff(a, b, prefix=""):
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix[:-1]}: {a!r} -> {b!r}"]


# ----------------------------------------------------------------------------- the run


def _log(msg: str) -> None:
    typer.echo(msg, err=True)


def _missing_dirs(out: Path) -> list[Path]:
    """out and those of its parents that do not exist yet, outermost first."""
    missing, p = [], out.absolute()
    while not p.exists():
        missing.append(p)
        p = p.parent
    return missing[::-1]


def run_experiment(rig_cfg: RigConfig, task_cfg: TaskConfig, gps_cfg: GPSConfig, *,
                   iterations: int = 40, seeds: int = 1, seed: int = 0, out="runs/pour",
                   resume: bool = False, overwrite: bool = False, eval_fills: int = 50,
                   progress: bool = True, figures: bool = True, max_to_keep: int = 3,
                   devices: Optional[int] = None, stop_on_nonfinite: bool = True,
                   log=_log) -> dict:
    """Run GPS for `iterations` iterations on `seeds` seeds (seed, ..., seed + seeds - 1)
    and return the results dict (the content of out/results.json, see the module doc).

    Everything is validated (ValueError) before anything is written to out; then the run
    takes out's lock (:class:`RunLock`; ValueError when another run holds it), checks and
    restores the checkpoint to resume from, compiles, and writes. A run that fails before
    its first checkpoint leaves out as it found it.
    resume: continue from the latest intact checkpoint in out/checkpoints (from scratch if
    none; a damaged one is reported and moved to out/checkpoints_damaged);
    overwrite: delete out's checkpoints first (otherwise existing ones are refused).
    eval_fills: fills of the generalization test (0: none). figures: write Figure 3.
    devices: how many devices the seeds are split over (see :func:`seed_devices`; default
    the most that divide seeds); the results equal the one-device run's up to rounding.
    stop_on_nonfinite: stop with :class:`NonFiniteError` at the first iteration whose
    health check finds a non-finite quantity (gpsjax.health), without checkpointing it;
    False: record it and go on. log: where notes go (stderr).
    """
    validate(rig_cfg, task_cfg, gps_cfg, iterations=iterations, seeds=seeds, seed=seed,
             eval_fills=eval_fills)
    if isinstance(max_to_keep, bool) or not isinstance(max_to_keep, int) or max_to_keep < 1:
        raise ValueError(f"max_to_keep={max_to_keep!r}: must be an integer >= 1")
    if resume and overwrite:
        raise ValueError("resume and overwrite exclude each other")
    if not isinstance(stop_on_nonfinite, bool):
        raise ValueError(f"stop_on_nonfinite={stop_on_nonfinite!r}: must be true or false")
    out = check_out(out)
    config = experiment_config(rig_cfg, task_cfg, gps_cfg, iterations=iterations, seeds=seeds,
                               seed=seed, eval_fills=eval_fills)
    devices = seed_devices(seeds, devices)

    # Every check has passed. From here the run holds out's lock.
    made = _missing_dirs(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        lock = RunLock(out)
        note = lock.acquire()
    except BaseException as e:
        for d in made[::-1]:
            if d.is_dir() and not any(d.iterdir()):
                d.rmdir()
        if isinstance(e, OSError):
            raise ValueError(f"out={str(out)!r}: cannot be written ({e})") from None
        raise
    ckpt_dir = out / "checkpoints"
    found = {p: p.exists() for p in (ckpt_dir, ckpt_dir / CONFIG_FILE, out / "results.json",
                                     out / "errors.csv")}
    steps, checkpointed = [], False
    try:
        if note:
            log(note)
        steps = [] if overwrite else _check_resumable(out, config, iterations, resume)
        damaged = []
        if steps:  # restored before the compile: a damaged checkpoint shows at once
            start, state, hist, damaged = _restore_intact(
                ckpt_dir, steps, state_shape(rig_cfg, task_cfg, gps_cfg, seeds, devices), log)

        # A folder without checkpoints gets its config now: a run killed from here on
        # leaves at most this file (and the lock), which a plain rerun accepts.
        prewritten = not checkpoint_steps(ckpt_dir)
        if prewritten:
            ckpt_dir.mkdir(exist_ok=True)
            write_json(ckpt_dir / CONFIG_FILE, config)

        misses = _build_programs.cache_info().misses
        progs = build_programs(rig_cfg, task_cfg, gps_cfg, seeds, devices)
        compile_s = progs.compile_s if _build_programs.cache_info().misses > misses else 0.0
        if eval_fills:
            evaluate, t_eval = progs.evaluate(eval_fills)
            compile_s += t_eval

        # Nothing but the lock (and the config of a folder without checkpoints) has been
        # written up to here.
        for p in _stale_temporaries(out):
            p.unlink(missing_ok=True)
        if overwrite and ckpt_dir.exists():
            shutil.rmtree(ckpt_dir)
        _move_damaged(out, damaged)
        mngr = _manager(ckpt_dir, max_to_keep)
        if not prewritten or overwrite:
            write_json(ckpt_dir / CONFIG_FILE, config)
        keys = seed_keys(seed, seeds)

        if steps:
            rows, timing = hist["rows"], hist["timing"]
            timing["compile_s"] += compile_s
        else:
            t0 = time.perf_counter()
            state = jax.block_until_ready(progs.init(progs.place(keys)))
            rows, timing = [], {"compile_s": compile_s, "run_s": time.perf_counter() - t0}
            start = 0

        results = {"config": config, "fills_g": task_cfg.fills.tolist(), "iterations": rows,
                   "converged_iteration": None, "summary": None, "generalization": None,
                   "timing": timing, "device": device(), "devices_used": devices,
                   "versions": versions(), "compilation_cache": use_compilation_cache(None),
                   "status": "running", "stopped": None}

        def refresh():
            results["summary"] = summarize(results)
            results["converged_iteration"] = results["summary"]["converged_iteration"]

        from tqdm.auto import tqdm

        bar = tqdm(total=iterations, initial=start, desc="GPS", unit="it", disable=not progress,
                   dynamic_ncols=True)
        if progress:
            bar.write(f"compiled in {compile_s:.1f} s" + (" (cached in this process)" if not compile_s else "")
                      + (f"; resuming after iteration {start}" if start else ""))
        # results.json is rewritten after every iteration, unless writing it costs more than
        # 5 % of the time since the last write (a long run's file grows); always at the end
        last_write, write_cost = -math.inf, 0.0
        try:
            for i in range(start + 1, iterations + 1):
                t0 = time.perf_counter()
                new_state, metrics = progs.iteration(state)
                metrics = sh.gather(metrics)
                wall = time.perf_counter() - t0
                timing["run_s"] += wall
                rows.append(iteration_row(i, metrics, wall, seed))
                if rows[-1]["nonfinite"]:
                    msg = _nonfinite_message(rows[-1], i - 1 if i > 1 else None, out, stop_on_nonfinite)
                    if stop_on_nonfinite:
                        results["status"] = "stopped"
                        results["stopped"] = {"iteration": i, "nonfinite": rows[-1]["nonfinite"],
                                              "seeds": rows[-1]["nonfinite_seeds"], "message": msg}
                        refresh()
                        write_outputs(out, results)
                        raise NonFiniteError(msg, i, rows[-1]["nonfinite"], rows[-1]["nonfinite_seeds"],
                                             i - 1 if i > 1 else None)
                    bar.write(msg) if progress else log(msg)
                state = new_state
                _save(mngr, i, state, {"rows": rows, "timing": timing})
                checkpointed = True
                refresh()
                if time.perf_counter() - last_write >= 20 * write_cost:
                    t_w = time.perf_counter()
                    write_outputs(out, results)
                    last_write = time.perf_counter()
                    write_cost = last_write - t_w
                post = {k: f"{rows[-1][k]:.1f}g" if rows[-1][k] is not None else "nan"
                        for k in ("mean_abs_error_g", "max_abs_error_g")}
                bar.set_postfix(mean=post["mean_abs_error_g"], max=post["max_abs_error_g"])
                bar.update(1)
        finally:
            bar.close()
            mngr.wait_until_finished()
            mngr.close()

        refresh()
        if eval_fills:
            fills = eval_fill_values(task_cfg, eval_fills)
            ekeys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(EVAL_KEY_SEED), seed + k)
                               for k in range(seeds)])
            t0 = time.perf_counter()
            err = np.asarray(sh.gather(evaluate(state.params, jnp.asarray(fills), progs.place(ekeys))),
                             np.float64)
            timing["run_s"] += time.perf_counter() - t0
            ok = bool(np.all(np.isfinite(err)))
            with np.errstate(invalid="ignore"):
                results["generalization"] = finite_or_none({
                    "fills_g": fills.tolist(),
                    "errors_g": (err[0] if seeds == 1 else err).tolist(),
                    "mean_abs_error_g": float(np.mean(np.abs(err))),
                    "max_abs_error_g": float(np.max(np.abs(err))),
                    "std_error_g": float(np.std(err)),
                    "within_tolerance": float(np.mean(np.abs(err) <= TOLERANCE_G)),
                    "status": "ok" if ok else "nonfinite",
                })
            if not ok:
                log("generalization: the final policy's errors are not finite (null in results.json)")
        results["status"] = "done"
        write_outputs(out, results)
        if figures:
            from gpsjax import plots

            plots.save_figure3(results, out)
        return results
    except BaseException as e:
        if not checkpointed and not steps:  # the folder as it was found
            if not found[ckpt_dir] and ckpt_dir.exists():
                shutil.rmtree(ckpt_dir, ignore_errors=True)
            elif not found[ckpt_dir / CONFIG_FILE]:
                (ckpt_dir / CONFIG_FILE).unlink(missing_ok=True)
            if not isinstance(e, NonFiniteError):  # a stopped run keeps its record
                for p in (out / "results.json", out / "errors.csv"):
                    if not found[p]:
                        p.unlink(missing_ok=True)
            for p in _stale_temporaries(out):
                p.unlink(missing_ok=True)
        raise
    finally:
        lock.release()
        if not checkpointed:
            for d in made[::-1]:
                if d.is_dir() and not any(d.iterdir()):
                    d.rmdir()


def _nonfinite_message(row: dict, checkpoint: Optional[int], out: Path, stop: bool) -> str:
    first = row["nonfinite"][0]
    others = row["nonfinite"][1:]
    seeds = row["nonfinite_seeds"]
    msg = (f"iteration {row['iteration']}: non-finite {first}: {health.DESCRIPTIONS[first]} holds NaN "
           f"or inf (seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))})"
           + (f"; also non-finite: {', '.join(others)}" if others else "")
           + f"; status {row['diagnostics'].get('dynamics_status_max')} of the dynamics fit, "
             f"{row['diagnostics'].get('policy_fit_status_max')} of the policy fit, "
             f"{row['diagnostics'].get('ilqg_status_max')} of iLQG.")
    if not stop:
        return msg + " Going on (--keep-going)."
    where = (f"the latest checkpoint is iteration {checkpoint}, the state before it"
             if checkpoint else "no checkpoint was written")
    return (msg + f" Stopped: {where}; results.json in {str(out)!r} records the iteration. "
            f"Pass --keep-going to run through non-finite iterations.")


# ----------------------------------------------------------------------------- command line

app = typer.Typer(add_completion=False, rich_markup_mode=None,
                  help="Guided policy search on the simulated pouring rig (the paper's experiment).")

_D_RIG, _D_TASK, _D_GPS = RigConfig(), TaskConfig(), GPSConfig()

# config field -> the option that sets it, to name the option in error messages
_OPTION_OF = {
    "history": "--history", "num_conditions": "--conditions", "target_g": "--target",
    "fill_min_g": "--fill-min", "fill_max_g": "--fill-max", "horizon": "--horizon",
    "rate_hz": "--rate-hz", "cup_radius_cm": "--cup-radius", "cup_height_cm": "--cup-height",
    "scale_window_min_s": "--scale-window-min", "scale_window_max_s": "--scale-window-max",
    "scale_noise_g": "--scale-noise", "inner_steps": "--inner-steps", "iterations": "--iterations",
    "seeds": "--seeds", "seed": "--seed", "eval_fills": "--eval-fills", "max_to_keep": "--max-to-keep",
    "devices": "--devices", "out": "--out",
}


def _bad(e: Exception) -> typer.BadParameter:
    """A config's ValueError ("field=value: why") as a usage error naming the option."""
    msg = str(e)
    head = msg.split(":", 1)[0]
    if head.startswith("--set"):
        return typer.BadParameter(msg, param_hint="'--set'")
    field = head.split("=", 1)[0].strip() if "=" in head else None
    hint = _OPTION_OF.get(field)
    return typer.BadParameter(msg, param_hint=f"'{hint}'" if hint else None)


@app.command()
def main(
    iterations: int = typer.Option(40, help="GPS iterations to run (in all, counting resumed ones)."),
    seed: int = typer.Option(0, help="Seed of the first run (PRNGKey(seed))."),
    seeds: int = typer.Option(1, help="Independent runs, vmapped in one program; run k uses seed + k."),
    history: int = typer.Option(_D_TASK.history, help="n: states in the policy's and the dynamics' "
                                "input (the current one + n - 1 previous)."),
    conditions: int = typer.Option(_D_TASK.num_conditions, help="Training conditions: initial fills "
                                   "evenly spaced over [fill-min, fill-max]."),
    target: float = typer.Option(_D_TASK.target_g, help="Grams to pour (below --fill-min)."),
    fill_min: float = typer.Option(_D_TASK.fill_min_g, help="Smallest initial fill (g)."),
    fill_max: float = typer.Option(_D_TASK.fill_max_g, help="Largest initial fill (g), at most the "
                                   "cup's capacity pi R^2 H."),
    horizon: int = typer.Option(_D_TASK.horizon, help="T: control steps per rollout."),
    rate_hz: float = typer.Option(_D_TASK.rate_hz, help="Control rate (Hz); a whole number of "
                                  "scale samples per step."),
    cup_radius: float = typer.Option(_D_RIG.cup_radius_cm, help="Rig: the cup's radius (cm)."),
    cup_height: float = typer.Option(_D_RIG.cup_height_cm, help="Rig: the cup's height (cm)."),
    scale_window_min: float = typer.Option(_D_RIG.scale_window_min_s, help="Rig: shortest moving-"
                                           "average window of the scale (s), drawn per rollout."),
    scale_window_max: float = typer.Option(_D_RIG.scale_window_max_s, help="Rig: longest one (s)."),
    scale_noise: float = typer.Option(_D_RIG.scale_noise_g, help="Rig: std of the scale's reading "
                                      "noise (g)."),
    eval_fills: int = typer.Option(50, help="Generalization: evaluate the final policy on this many "
                                   "fills drawn uniformly from [fill-min, fill-max] (fixed seed, no "
                                   "training condition); 0 skips it."),
    out: Path = typer.Option(Path("runs/pour"), help="Output directory: results.json, errors.csv, "
                             "fig3a_errors.png, fig3b_mean_std.png, checkpoints/."),
    resume: bool = typer.Option(False, help="Continue from the latest checkpoint in OUT (which must "
                                "come from the same config); from scratch if there is none."),
    overwrite: bool = typer.Option(False, help="Delete the checkpoints in OUT and start afresh."),
    progress: bool = typer.Option(True, help="Show a progress bar (mean and max |error|)."),
    figures: bool = typer.Option(True, help="Draw Figure 3 into OUT at the end."),
    animate: bool = typer.Option(False, help="Write OUT/pour.gif at the end: the final policy (seed "
                                 "SEED) pouring three fills (gpsjax.animation.animate_run)."),
    max_to_keep: int = typer.Option(3, help="Checkpoints kept (the latest ones)."),
    keep_going: bool = typer.Option(False, "--keep-going", help="Run through iterations whose health "
                                    "check finds NaN or inf (recorded as null with a status in "
                                    "results.json); by default the run stops at the first one."),
    inner_steps: Optional[int] = typer.Option(None, hidden=True, help="iLQG + policy-fit pairs per "
                                              "iteration (default: GPSConfig's)."),
    devices: Optional[int] = typer.Option(None, help="Devices to split the seeds over (each runs "
                                          "seeds / devices of them); must divide --seeds. Default: "
                                          "the most of JAX's devices that divide --seeds."),
    compilation_cache: bool = typer.Option(True, help="Keep compiled programs in JAX's persistent "
                                           "cache (--cache-dir), so a rerun of a configuration starts at once."),
    cache_dir: Path = typer.Option(None, help="The compilation cache's folder (default "
                                   "$XDG_CACHE_HOME/gpsjax/jax, i.e. ~/.cache/gpsjax/jax).",
                                   show_default=False),
    overrides: Optional[list[str]] = typer.Option(None, "--set", metavar="KEY=VALUE", help="Advanced: override any config field, "
                                        "SECTION.FIELD=VALUE with SECTION rig, task or gps (nested: "
                                        "gps.policy_fit.num_steps=50), VALUE as JSON. Repeatable; "
                                        "applied after the other options."),
) -> None:
    """Run guided policy search on the pouring rig, write the results, the figures and
    checkpoints to OUT, and print a summary. Bad values fail before anything is written."""
    try:
        rig_cfg = RigConfig(cup_radius_cm=cup_radius, cup_height_cm=cup_height,
                            scale_window_min_s=scale_window_min, scale_window_max_s=scale_window_max,
                            scale_noise_g=scale_noise)
        task_cfg = TaskConfig(horizon=horizon, rate_hz=rate_hz, num_conditions=conditions,
                              fill_min_g=fill_min, fill_max_g=fill_max, target_g=target, history=history)
        gps_kw = {"history": history}
        if inner_steps is not None:
            gps_kw["inner_steps"] = inner_steps
        gps_cfg = GPSConfig(**gps_kw)
        rig_cfg, task_cfg, gps_cfg = apply_overrides(rig_cfg, task_cfg, gps_cfg, overrides or ())
        validate(rig_cfg, task_cfg, gps_cfg, iterations=iterations, seeds=seeds, seed=seed,
                 eval_fills=eval_fills)
        if compilation_cache:
            use_compilation_cache(cache_dir or default_cache_dir())
        res = run_experiment(rig_cfg, task_cfg, gps_cfg, iterations=iterations, seeds=seeds, seed=seed,
                             out=out, resume=resume, overwrite=overwrite, eval_fills=eval_fills,
                             progress=progress, figures=figures, max_to_keep=max_to_keep,
                             devices=devices, stop_on_nonfinite=not keep_going)
    except ValueError as e:
        raise _bad(e) from None
    except NonFiniteError as e:
        typer.echo(f"Error: {e}", err=True)
        raise typer.Exit(3) from None
    s, t = res["summary"], res["timing"]
    typer.echo(f"compile {t['compile_s']:.1f} s, run {t['run_s']:.1f} s on {res['device']}"
               + (f", seeds split over {res['devices_used']}" if res["devices_used"] > 1 else ""))
    fmt = lambda v: "nan" if v is None else f"{v:.2f}"
    if res["iterations"]:
        last = res["iterations"][-1]
        typer.echo(f"iteration {last['iteration']}: mean |error| {fmt(last['mean_abs_error_g'])} g, "
                   f"max {fmt(last['max_abs_error_g'])} g, std {fmt(last['std_error_g'])} g")
    typer.echo(f"converged (all within {TOLERANCE_G:g} g) at iteration: {s['converged_iteration']}")
    if res["generalization"]:
        g = res["generalization"]
        typer.echo(f"generalization on {len(g['fills_g'])} fills: mean |error| "
                   f"{fmt(g['mean_abs_error_g'])} g, max {fmt(g['max_abs_error_g'])} g")
    typer.echo(f"results in {out}")
    if animate:
        from gpsjax import animation

        typer.echo("animation in {} ({})".format(*animation.animate_run(out, seed)))


if __name__ == "__main__":
    app()
