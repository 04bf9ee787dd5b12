"""Rig throughput: 25-second rollouts per second and physics steps per second.

    python experiments/bench_rig.py [--quick] [--batches 10,1024,16384] [--unroll 1x1,5x1]
                                    [--dtype float64,float32] [--name rig]

Batched MJX rollouts (jit of vmap of the T-step scan) beside plain MuJoCo stepping
the same wrist model in a Python loop (the physics alone, no water or scale).
--unroll: MJX rows for each Rig.unroll (substeps x samples: how many iterations of the rig's
two inner loops one loop body holds; the results do not depend on it, the program's size does;
"default", the default: make_rig's for this platform, gpsjax.rig.rig.default_unroll).
--dtype: MJX rows for each RigConfig.dtype, the physics' precision (default float64).
Writes benchmarks/<name>[_<platform>].json and .md.
"""

from __future__ import annotations

import argparse
import time

import gpsjax  # noqa: F401
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from bench_common import machine, parse_unrolls, time_call, write
from gpsjax.config import RigConfig, TaskConfig
try:
    from gpsjax.config import RIG_DTYPES
except ImportError:  # (trees before 2026-12-22: float64 only)
    RIG_DTYPES = ("float64",)
from gpsjax.rig import wrist
from gpsjax.rig.rig import make_rig, rollout

COLUMNS = ["implementation", "batch", "compile_s", "run_s", "rollouts_per_s", "physics_steps_per_s"]


def _policy(carry, s, t, key):
    # a closed loop on the reading, so the scan cannot be simplified away
    return carry, jnp.reshape(0.004 * s[1] - 0.3 * (t > 20), (1,))


def mjx_row(batch: int, repeats: int = 3, unroll: tuple[int, int] | None = None, dtype: str = "float64") -> dict:
    """unroll: Rig.unroll (None: make_rig's default for this platform); dtype: RigConfig.dtype.
    bench_speed runs this file against older trees too: those before 3990e2b take no unroll
    and have none, those before 2026-12-22 have no dtype (float64)."""
    rig_cfg, task_cfg = (RigConfig() if dtype == "float64" else RigConfig(dtype=dtype)), TaskConfig()
    rig = make_rig(rig_cfg, task_cfg) if unroll is None else make_rig(rig_cfg, task_cfg, unroll=unroll)
    unroll = getattr(rig, "unroll", (1, 1))
    fills = jnp.linspace(task_cfg.fill_min_g, task_cfg.fill_max_g, batch)
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    fn = jax.jit(jax.vmap(lambda f, k: rollout(rig, _policy, 0.0, f, k).error))
    compile_s, run_s = time_call(fn, fills, keys, repeats=repeats)
    steps = task_cfg.horizon * round(task_cfg.dt / rig_cfg.physics_dt)
    name = ("MJX rollout (jit+vmap)" + ("" if unroll == (1, 1) else f", unroll {unroll[0]}x{unroll[1]}")
            + ("" if dtype == "float64" else f", {dtype}"))
    return {"implementation": name, "batch": batch, "compile_s": compile_s,
            "run_s": run_s, "rollouts_per_s": batch / run_s, "physics_steps_per_s": batch * steps / run_s}


def mujoco_row(n_rollouts: int = 3) -> dict:
    rig_cfg, task_cfg = RigConfig(), TaskConfig()
    m = wrist.mj_model(rig_cfg)
    d = mujoco.MjData(m)
    steps = task_cfg.horizon * round(task_cfg.dt / rig_cfg.physics_dt)
    t0 = time.perf_counter()
    for _ in range(n_rollouts):
        mujoco.mj_resetData(m, d)
        for i in range(steps):
            d.ctrl[0] = 0.5 if i < steps // 2 else -0.5
            d.qfrc_applied[0] = -0.05 * np.sin(d.qpos[0])
            mujoco.mj_step(m, d)
    run_s = (time.perf_counter() - t0) / n_rollouts
    return {"implementation": "plain MuJoCo, Python loop (wrist only)", "batch": 1, "compile_s": 0.0,
            "run_s": run_s, "rollouts_per_s": 1 / run_s, "physics_steps_per_s": steps / run_s}


def run(batches=(10, 1024, 16384), repeats: int = 3, unrolls=(None,), dtypes=("float64",)) -> list[dict]:
    rows = []
    if jax.devices()[0].platform == "cpu":
        rows.append(mujoco_row())
        print(rows[-1], flush=True)
    for b in batches:
        for unroll in unrolls:
            for dtype in dtypes:
                rows.append(mjx_row(b, repeats, unroll, dtype))
                print(rows[-1], flush=True)
    return rows


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", default="10,1024,16384", help="comma-separated batch sizes")
    p.add_argument("--quick", action="store_true", help="batches 10 and 64 only")
    p.add_argument("--repeats", type=int, default=3, help="timed calls after the first (median)")
    p.add_argument("--note", default="", help="a sentence for the table (how it was measured)")
    p.add_argument("--unroll", default="default",
                   help="comma-separated Rig.unroll values, SUBSTEPSxSAMPLES or 'default' (the platform's)")
    p.add_argument("--dtype", default="float64", help="comma-separated RigConfig.dtype values")
    p.add_argument("--name", default="rig", help="benchmarks/<name>[_<platform>].{json,md}")
    a = p.parse_args()
    dtypes = tuple(d.strip() for d in a.dtype.split(","))
    bad = [d for d in dtypes if d not in RIG_DTYPES]
    if bad:
        p.error(f"--dtype {a.dtype!r}: {bad[0]!r} is not one of {RIG_DTYPES}")
    batches = (10, 64) if a.quick else tuple(int(b) for b in a.batches.split(","))
    try:
        unrolls = parse_unrolls(a.unroll)
    except ValueError as e:
        p.error(str(e))
    rows = run(batches, a.repeats, unrolls, dtypes)
    plat = jax.devices()[0].platform
    md = write(a.name, rows, COLUMNS, f"Rig rollouts (T = 50 steps of 0.5 s, 2,500 physics steps), {plat}",
               suffix="" if plat == "cpu" else f"_{plat}", note=a.note)
    print(md)
    print(machine())


if __name__ == "__main__":
    main()
