"""GPS seeds sharded over 1, 2, 4, 8 devices: seed-iterations per second and scaling efficiency.

    python experiments/bench_sharding.py [--quick] [--seeds-per-device 8] [--devices 1,2,4,8]
                                         [--methods shard_map,jit]

Weak scaling: D devices run D x seeds_per_device seeds, one GPS iteration
(gpsjax.gps, the real MJX rig, the default configs unless --quick) per call of
gpsjax.sharding.sharded_iteration. seed-iterations/s = seeds / median iteration
time; efficiency = (seed-iterations/s on D) / (D x that per device on the fewest
devices run, normally 1). The states
come from one unsharded init of all seeds (one compile), cut to each D's seeds.

--quick: a tiny problem (T = 10, 3 conditions, history 2, 2 inner steps, short
fits) with 2 seeds per device, for a smoke run. On a CPU, try it with
XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu: the "devices"
then share the host's few cores, so the numbers say nothing about scaling.

Several hosts: start the same command on each, with --coordinator HOST0:PORT
--num-processes P --process-id i (i = 0 .. P-1); then only all devices are run
(a single-host run gives the baseline), and process 0 writes the files.

Writes benchmarks/sharding.json and .md (sharding_gpu.* on a GPU).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
from pathlib import Path

import gpsjax  # noqa: F401  (float64)
import jax
import numpy as np

from bench_common import BENCH_DIR, machine, markdown_table, time_call
from gpsjax import sharding as sh
from gpsjax.config import RigConfig, TaskConfig
from gpsjax.gps import GPSConfig, make_gps
from gpsjax.tasks.pouring import make_pouring, tiny_configs

COLUMNS = ["method", "devices", "seeds", "compile_s", "iteration_s", "seed_iters_per_s", "efficiency"]
REPO = Path(__file__).resolve().parent.parent


def problem(quick: bool):
    """(init, iteration, description) of the benchmarked GPS problem."""
    if quick:
        _, task, cfg = tiny_configs()
    else:
        task, cfg = TaskConfig(), GPSConfig()
    init, iteration, *_ = make_gps(make_pouring(RigConfig(), task, cfg).problem, cfg)
    desc = (f"T = {task.horizon}, {task.num_conditions} conditions, history {cfg.history}, "
            f"{cfg.inner_steps} inner steps, policy fit {cfg.policy_fit.num_steps} steps, "
            f"EM {cfg.dynamics.em_iters} iterations")
    return init, iteration, desc


def device_counts(available: int, requested=None) -> list[int]:
    if jax.process_count() > 1:
        # a mesh over some hosts' devices only would leave the other processes out of its program
        if requested not in (None, [available]):
            raise ValueError(f"devices={requested!r}: on {jax.process_count()} processes only all "
                             f"{available} devices can be benchmarked")
        return [available]
    if requested is None:
        counts = [d for d in (1, 2, 4, 8, 16, 32) if d <= available]
        return counts + ([available] if available not in counts else [])
    bad = [d for d in requested if not 1 <= d <= available]
    if bad:
        raise ValueError(f"devices={bad!r}: jax.devices() has {available}")
    return list(requested)


def run(quick: bool = False, seeds_per_device: int | None = None, devices=None,
        methods=("shard_map",), repeats: int | None = None) -> list[dict]:
    spd = seeds_per_device or (2 if quick else 8)
    repeats = repeats or (2 if quick else 5)
    counts = device_counts(len(jax.devices()), devices)
    init, iteration, desc = problem(quick)
    keys = jax.random.split(jax.random.PRNGKey(0), spd * max(counts))
    states = jax.block_until_ready(jax.jit(jax.vmap(init))(keys))
    rows = []
    for method in methods:
        base = None
        for D in counts:
            mesh = sh.seed_mesh(jax.devices()[:D])
            S = spd * D
            st = sh.shard_states(jax.tree.map(lambda x: x[:S], states), mesh)
            step = sh.sharded_iteration(iteration, mesh, method=method)
            compile_s, run_s = time_call(step, st, repeats=repeats)
            thr = S / run_s
            base = thr / D if base is None else base  # per device, on the fewest devices
            rows.append(dict(method=method, devices=D, seeds=S, compile_s=compile_s, iteration_s=run_s,
                             seed_iters_per_s=thr, efficiency=thr / (D * base), problem=desc))
            print(rows[-1], flush=True)
    return rows


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiny problem, 2 seeds per device")
    p.add_argument("--seeds-per-device", type=int, default=None)
    p.add_argument("--devices", default=None, help="comma-separated device counts (default 1, 2, 4, 8 <= available)")
    p.add_argument("--methods", default="shard_map", help=f"comma-separated, of {sh.METHODS}")
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--coordinator", default=None, help="host:port of process 0 (several hosts)")
    p.add_argument("--num-processes", type=int, default=1)
    p.add_argument("--process-id", type=int, default=0)
    a = p.parse_args()
    sh.initialize_distributed(a.coordinator, a.num_processes, a.process_id)
    if not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", str(REPO / ".jax_cache"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    devices = None if a.devices is None else [int(d) for d in a.devices.split(",")]
    rows = run(a.quick, a.seeds_per_device, devices, tuple(a.methods.split(",")), a.repeats)

    if jax.process_index() != 0:
        return
    plat = jax.devices()[0].platform
    suffix = "" if plat == "cpu" else "_gpu"
    desc = {
        "machine": machine(), "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(), "devices": [str(d) for d in jax.devices()],
        "xla_flags": os.environ.get("XLA_FLAGS", ""), "jax": jax.__version__,
    }
    BENCH_DIR.mkdir(exist_ok=True)
    (BENCH_DIR / f"sharding{suffix}.json").write_text(json.dumps({**desc, "rows": rows}, indent=2))
    note = ""
    if plat == "cpu":
        note = (f"\nA smoke run on a CPU: the {len(jax.devices())} devices are host devices forced by "
                f"XLA_FLAGS ({desc['xla_flags'] or 'none'}) sharing {os.cpu_count()} cores, so the "
                "numbers say nothing about scaling across accelerators.\n")
    md = (f"### GPS seeds sharded over devices ({plat}, weak scaling, "
          f"{rows[0]['seeds'] // rows[0]['devices']} seeds per device)\n\n"
          f"Machine: {desc['machine']}; devices: {len(jax.devices())}. Problem: {rows[0]['problem']}. "
          "One GPS iteration per call; compile_s = first call - median call; "
          "efficiency = throughput / (devices x throughput on 1 device).\n"
          f"{note}\n{markdown_table(rows, COLUMNS)}\n")
    (BENCH_DIR / f"sharding{suffix}.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
