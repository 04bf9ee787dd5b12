"""Where a physics step's time goes: the wrist's mjx.step, the water's head, the whole rig.

    python experiments/bench_rig_parts.py [--batches 10,16384] [--name NAME]

Each part runs 2,500 dependent steps (one 25-second rollout) under jit of vmap over the
batch: the wrist alone (mjx.step with the water's load), the water alone (the head and the
outflow on a tilt that sweeps past 90 degrees), and the whole rig rollout. On a GPU at a
small batch each step's cost is its depth (kernel launches and loop syncs), so the table's
microseconds per step say which part to cut; run it again with other XLA_FLAGS to compare
compiler settings. Writes benchmarks/rig_parts[_<name>].json and .md.
"""

from __future__ import annotations

import argparse
import os

import gpsjax  # noqa: F401
import jax
import jax.numpy as jnp
from jax import lax
from mujoco import mjx

from bench_common import time_call, write
from bench_rig import _policy
from gpsjax.config import RigConfig, TaskConfig
from gpsjax.rig import water, wrist
from gpsjax.rig.rig import make_rig, rollout

STEPS = 2500
COLUMNS = ["part", "batch", "compile_s", "run_s", "us_per_step", "physics_steps_per_s"]


def _wrist(rig_cfg, model):
    def one(fill, key):
        d = mjx.make_data(model).replace(qpos=jnp.full((1,), rig_cfg.joint_min))
        body = lambda d, i: (wrist.step(model, d, 2.0 * jnp.sin(0.004 * i), fill, rig_cfg), None)
        return lax.scan(body, d, jnp.arange(STEPS))[0].qpos[0]
    return one


def _water(rig_cfg):
    c = rig_cfg

    def one(fill, key):
        def body(carry, i):
            V, h = carry
            theta = 2.0 * i / STEPS  # 0 to 2 rad: upright, tilted, past 90 degrees
            poured, h = water.outflow_and_head(theta, V, c.physics_dt, c.cup_radius_cm, c.cup_height_cm,
                                               c.discharge_coeff, c.gravity_cm_s2, c.head_threshold_cm,
                                               guess=h)
            return (V - poured, h), None
        return lax.scan(body, (fill, jnp.zeros(())), jnp.arange(STEPS))[0][0]
    return one


def run(batches, parts, repeats=2) -> list[dict]:
    rig_cfg, task_cfg = RigConfig(), TaskConfig()
    rig = make_rig(rig_cfg, task_cfg)
    fns = {"wrist (mjx.step)": _wrist(rig_cfg, rig.model), "water (head + outflow)": _water(rig_cfg),
           "whole rig rollout": lambda f, k: rollout(rig, _policy, 0.0, f, k).error}
    rows = []
    for b in batches:
        fills = jnp.linspace(task_cfg.fill_min_g, task_cfg.fill_max_g, b)
        keys = jax.random.split(jax.random.PRNGKey(0), b)
        for name, fn in fns.items():
            if not any(p in name for p in parts):
                continue
            c, r = time_call(jax.jit(jax.vmap(fn)), fills, keys, repeats=repeats)
            rows.append({"part": name, "batch": b, "compile_s": c, "run_s": r,
                         "us_per_step": 1e6 * r / STEPS, "physics_steps_per_s": b * STEPS / r})
            print(rows[-1], flush=True)
    return rows


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", default="10,16384")
    p.add_argument("--parts", default="wrist,water,whole", help="comma-separated: wrist, water, whole")
    p.add_argument("--name", default="", help="suffix of the output files (e.g. the XLA flags tried)")
    a = p.parse_args()
    rows = run([int(b) for b in a.batches.split(",")], a.parts.split(","))
    plat = jax.devices()[0].platform
    suffix = (f"_{a.name}" if a.name else "") + ("" if plat == "cpu" else f"_{plat}")
    note = f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}."
    print(write("rig_parts", rows, COLUMNS, f"Where a physics step's time goes ({plat})", suffix, note))


if __name__ == "__main__":
    main()
