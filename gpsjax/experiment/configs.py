"""The experiment's configuration: ``--set`` overrides, validation, the config record, seeds.

Every check that can fail runs here, before anything is compiled or written.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from gpsjax.config import TASK_ABSENT_FIELDS, RigConfig, TaskConfig, check_compatible
from gpsjax.gps import ABSENT_FIELDS, GPSConfig
from gpsjax.tasks.cost import make_pouring_cost
from gpsjax.rig.rig import OBS_DIM
from gpsjax.tasks.pouring import DU, TOLERANCE_G

EVAL_FILL_SEED = 20160516  # the generalization fills (numpy default_rng)
EVAL_KEY_SEED = 7  # the generalization rollouts' key, folded with each run's seed
MAX_SEED = 2**32 - 1  # seed + seeds - 1 at most: fold_in (the evaluation keys) takes 32-bit data
MAX_ITERATIONS = 10_000
MAX_EVAL_FILLS = 100_000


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


# pour.py --many-seeds: the settings that cut a many-seed study's bytes (README). float32 Adam
# steps and sample noise in the policy fits, and 2 eval draws (under the default rule only
# reported). On an H200 they took 1,024 seeds' iteration from 5.44 to 4.06 s, and 10-seed
# studies on two rigs, each precision alone and all three together, found the runs within the
# float64 runs' intervals (docs/study.md). The fourth, minibatches of 512 rows in the policy
# fits' Adam steps (bound by their bytes): 3.29 -> 3.01 s on an H100, and 20 seeds on each of
# two rigs within the three's intervals (RESULTS.md, "Minibatches of 512"). Applied before the
# --set overrides.
MANY_SEEDS = ("gps.policy_fit.step_dtype=float32", "gps.policy_fit.sample_dtype=float32", "gps.eval_draws=2",
              "gps.policy_fit.batch_size=512")

# fields that moved: the old spellings of --set keep working (and old configs restore,
# gpsjax.experiment.configs.upgrade_config)
MOVED = {"task.history": "gps.history", "gps.cost": "task.cost"}


def _moved(item: str) -> str:
    """item with a moved field's old key spelled as its new one."""
    key = item.split("=", 1)[0].strip()
    for old, new in MOVED.items():
        if key == old or key.startswith(old + "."):
            return new + item.strip()[len(old):]
    return item


def upgrade_config(config: dict) -> dict:
    """A run's recorded config (results.json's "config", checkpoints/experiment_config.json)
    in this version's layout: before it, the history length was also task.history, the cost's
    weights were gps.cost, and there was no gps.network; fields added to GPSConfig and
    TaskConfig later read as gps.ABSENT_FIELDS and config.TASK_ABSENT_FIELDS say (what the
    run did without them). The numbers are the same."""
    config = json.loads(json.dumps(config))
    task, gps = config.get("task"), config.get("gps")
    if isinstance(task, dict) and isinstance(gps, dict):
        history = task.pop("history", None)
        if history is not None:
            gps.setdefault("history", history)
        if "cost" in gps:
            task.setdefault("cost", gps.pop("cost"))
        gps.setdefault("network", "gated_relu")
        for top, absent in ((gps, ABSENT_FIELDS), (task, TASK_ABSENT_FIELDS)):  # fields made later
            for name, value in absent.items():
                *parents, leaf = name.split(".")
                section = top
                for p in parents:
                    section = section.setdefault(p, {})
                section.setdefault(leaf, value)
    return config


def apply_overrides(rig_cfg: RigConfig, task_cfg: TaskConfig, gps_cfg: GPSConfig, overrides=()):
    """Apply ``section.field[.field]=VALUE`` strings (section: rig, task or gps; VALUE
    parsed as JSON, else taken as a string) -> (rig_cfg, task_cfg, gps_cfg).

    All overrides are applied before the configs validate, so fields that constrain each
    other (gps.initial_rollouts and gps.policy_rollouts) can be changed in any order.
    Raises ValueError naming the bad override, or the bad value the configs reject.
    """
    cfgs = {"rig": rig_cfg, "task": task_cfg, "gps": gps_cfg}
    changes = {k: _Section() for k in cfgs}
    overrides = [_moved(i) for i in overrides]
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
    check_compatible(rig_cfg, task_cfg)
    make_pouring_cost(task_cfg.cost, task_cfg.horizon)
    check_memory(rig_cfg, task_cfg, gps_cfg, seeds=seeds, eval_fills=eval_fills)


def memory_estimate(task_cfg: TaskConfig, gps_cfg: GPSConfig, seeds: int = 1, eval_fills: int = 0) -> int:
    """A lower bound (bytes) of what one iteration holds at once: the rollout buffer, the
    dynamics fit's transition points and its [D, D] covariances per timestep and
    component (D = 2 dx + du), the fitted model, and the evaluation rollouts; float64,
    every condition and seed at once (they are vmapped)."""
    n, T, N = gps_cfg.history, task_cfg.horizon, task_cfg.num_conditions
    M, K = gps_cfg.max_rollouts, gps_cfg.dynamics.num_components
    dx, du = OBS_DIM * n, DU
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
        short = memory_estimate(task_cfg, dataclasses.replace(gps_cfg, history=1), seeds, eval_fills)
        head = (f"horizon={task_cfg.horizon!r}: with history={gps_cfg.history}" if short > have else
                f"history={gps_cfg.history!r}: with horizon={task_cfg.horizon}")
        raise ValueError(f"{head}, "
                         f"{task_cfg.num_conditions} conditions, {gps_cfg.max_rollouts} rollouts kept "
                         f"and {seeds} seed(s) the run needs at least {need / 2**30:.3g} GiB "
                         f"(the dynamics fit's covariances grow as (8 n + 1)^2 per timestep); "
                         f"this machine has {have / 2**30:.3g} GiB")


def experiment_config(rig_cfg, task_cfg, gps_cfg, *, iterations, seeds, seed, eval_fills) -> dict:
    """The "config" entry of results.json."""
    return {"rig": config_to_json(rig_cfg), "task": config_to_json(task_cfg),
            "gps": config_to_json(gps_cfg),
            "experiment": {"iterations": iterations, "seeds": seeds, "seed": seed,
                           "eval_fills": eval_fills, "tolerance_g": TOLERANCE_G,
                           "eval_fill_seed": EVAL_FILL_SEED, "eval_key_seed": EVAL_KEY_SEED}}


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
