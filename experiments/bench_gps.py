"""Wall time of one GPS iteration (10 conditions), split into dynamics fit, inner loop, rollouts.

    python experiments/bench_gps.py [--seeds 1,256] [--parts-seeds 1,1024] [--no-parts]
                                    [--set gps.FIELD=VALUE ...] [--name gps] [--chunk 1024]
                                    [--unroll 5x1]

For each seed count K the whole iteration is timed as one program (jit of vmap over
seeds; with --chunk, of gpsjax.sharding.over_seeds: that many seeds at a time); for each
count in --parts-seeds (default 1) its three parts are jitted (vmapped over that many seeds)
and timed apart, the inner loop also with 1 Adam step per policy fit (so the fits' own share
is the difference), to show which part grows with the batch. All on the init state: a run's
later iterations take longer (bench_states.py). --set changes the
algorithm's settings as pour.py's --set does (gps.* only, and rig.dtype, the physics'
precision: the rig and task are otherwise the defaults).
--unroll SUBSTEPSxSAMPLES: the rig's loop unrolling (Rig.unroll; default: make_rig's for this
platform), which changes the program and not the results.
Writes benchmarks/<name>[_<platform>].json and .md.
"""

from __future__ import annotations

import argparse
import dataclasses

import gpsjax  # noqa: F401
import jax

from bench_common import chunk_error, machine, parse_unrolls, time_call, write
from gpsjax.config import RigConfig, TaskConfig
from gpsjax.experiment.configs import apply_overrides
from gpsjax.gps import GPSConfig


COLUMNS = ["part", "seeds", "compile_s", "run_s", "seed_iterations_per_s", "peak_gb"]


def _gps(cfg: GPSConfig, unroll=None, rig_cfg=None):
    """The default GPS functions of whichever tree is on the path (unroll: the rig's, where
    given; trees before 2026-12-21 take none).

    bench_speed runs this file against older trees too; the ones before the task split
    (e.g. 1905018, the commit before the speed work) have no gpsjax.tasks and build GPS
    from the rig directly. Only their whole iteration is timed (parts=False)."""
    try:
        from gpsjax.tasks.pouring import make_pouring
    except ImportError:
        from gpsjax.gps import make_gps_parts
        from gpsjax.rig.rig import make_rig, rollout
        rig = make_rig(RigConfig(), TaskConfig())
        tc = rig.task_cfg
        return make_gps_parts(cfg, lambda p, c, f, k: rollout(rig, p, c, f, k), tc.fills,
                              T=tc.horizon, dt=tc.dt)
    from gpsjax.gps import make_gps
    task = make_pouring(RigConfig() if rig_cfg is None else rig_cfg, TaskConfig(), cfg,
                        **({} if unroll is None else {"unroll": unroll}))
    return make_gps(task.problem, cfg)


def configs_of(sets) -> tuple[RigConfig, GPSConfig]:
    """The rig's and GPS's configs of --set's gps.FIELD=VALUE and rig.dtype=VALUE items (the
    rig and the task otherwise the defaults); ValueError names a setting outside them."""
    if any(not (o.startswith("gps.") or o.startswith("rig.dtype=")) for o in sets):
        raise ValueError(f"--set {list(sets)}: only gps.* settings and rig.dtype (the rig and the task are "
                         f"the defaults)")
    rig_cfg, _, cfg = apply_overrides(RigConfig(), TaskConfig(), GPSConfig(), list(sets))
    return rig_cfg, cfg


def _over_seeds(fn, chunk):
    if chunk is None:  # (older trees have no gpsjax.sharding.over_seeds)
        return jax.vmap(fn)
    from gpsjax.sharding import over_seeds
    return over_seeds(fn, chunk)


def _peak_gb():
    """The device's peak memory in use so far (GB; None where JAX does not report it, as on
    the CPU)."""
    stats = jax.devices()[0].memory_stats() or {}
    return stats["peak_bytes_in_use"] / 1e9 if "peak_bytes_in_use" in stats else None


def run(seeds=(1,), parts=True, parts_seeds=(1,), repeats=3, cfg=None, chunk=None, unroll=None,
        rig_cfg=None) -> list[dict]:
    cfg = GPSConfig() if cfg is None else cfg
    g = _gps(cfg, unroll, rig_cfg)
    rig = "" if unroll is None else f", rig unroll {unroll[0]}x{unroll[1]}"
    rig += "" if rig_cfg is None or rig_cfg.dtype == "float64" else f", rig {rig_cfg.dtype}"
    rows = []
    for K in seeds:
        keys = jax.random.split(jax.random.PRNGKey(0), K)
        c_K = chunk if chunk and chunk < K else None
        states = jax.jit(_over_seeds(g.init, c_K))(keys)
        it = jax.jit(_over_seeds(g.iteration, c_K))
        c, r = time_call(it, states, repeats=repeats)
        rows.append({"part": "whole iteration" + ("" if c_K is None else f" ({c_K} seeds a chunk)") + rig,
                     "seeds": K, "compile_s": c, "run_s": r, "seed_iterations_per_s": K / r,
                     "peak_gb": _peak_gb()})
        print(rows[-1], flush=True)
    if parts and parts_seeds:  # the GPS functions with 1 Adam step per policy fit, built once
        one = _gps(dataclasses.replace(cfg, policy_fit=dataclasses.replace(cfg.policy_fit, num_steps=1)), unroll,
                   rig_cfg)
    for K in parts_seeds if parts else ():
        keys = jax.random.split(jax.random.PRNGKey(0), K)
        state = jax.jit(jax.vmap(g.init))(keys)
        key = jax.random.split(jax.random.PRNGKey(1), K)
        fit = jax.jit(jax.vmap(g.fit_dynamics))
        c, r = time_call(fit, state, key, repeats=3)
        rows.append({"part": "dynamics fit", "seeds": K, "compile_s": c, "run_s": r})
        dyn = fit(state, key)[0]
        c, r = time_call(jax.jit(jax.vmap(g.inner_loop)), state, dyn, key, repeats=3)
        rows.append({"part": "inner loop (10 x iLQG + policy fit)", "seeds": K, "compile_s": c, "run_s": r})
        # the same with 1 Adam step per policy fit: the difference is the fits' other steps
        c, r = time_call(jax.jit(jax.vmap(one.inner_loop)), state, dyn, key, repeats=3)
        rows.append({"part": "inner loop with 1 Adam step per policy fit", "seeds": K, "compile_s": c,
                     "run_s": r})
        # as the iteration collects: new and held policy, and the new one on the eval draws
        both = jax.jit(jax.vmap(lambda s, k: g.collect(s.params, k, s.params, s.eval_key)))
        c, r = time_call(both, state, key, repeats=3)
        S, D = cfg.samples_per_iteration, cfg.eval_draws
        rows.append({"part": f"rollouts (new and held policy 1 + {S} each, new on {D} eval draws, "
                             f"per condition)", "seeds": K, "compile_s": c, "run_s": r})
        for row in rows[-4:]:
            print(row, flush=True)
    return rows


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", default="1", help="comma-separated seed counts")
    p.add_argument("--parts-seeds", default="1", help="seed counts at which the parts are timed apart")
    p.add_argument("--no-parts", action="store_true", help="skip timing the parts apart")
    p.add_argument("--set", action="append", default=[], help="gps.FIELD=VALUE or rig.dtype=VALUE (repeatable)")
    p.add_argument("--name", default="gps", help="benchmarks/<name>[_<platform>].{json,md}")
    p.add_argument("--chunk", type=int, default=None,
                   help="whole iteration: seeds a chunk (gpsjax.sharding.over_seeds; default all at once)")
    p.add_argument("--unroll", default="default",
                   help="the rig's Rig.unroll, SUBSTEPSxSAMPLES (default: make_rig's for this platform)")
    a = p.parse_args()
    try:
        unrolls = parse_unrolls(a.unroll)
    except ValueError as e:
        p.error(str(e))
    if len(unrolls) != 1:
        p.error(f"--unroll {a.unroll!r}: one SUBSTEPSxSAMPLES or 'default'")
    unroll = unrolls[0]
    try:
        rig_cfg, cfg = configs_of(a.set)
    except ValueError as e:
        p.error(str(e))
    if chunk_error(a.seeds, a.chunk):
        p.error(chunk_error(a.seeds, a.chunk))
    rows = run(tuple(int(s) for s in a.seeds.split(",") if s), parts=not a.no_parts,
               parts_seeds=tuple(int(s) for s in a.parts_seeds.split(",") if s), cfg=cfg, chunk=a.chunk,
               unroll=unroll, rig_cfg=rig_cfg)
    plat = jax.devices()[0].platform
    print(write(a.name, rows, COLUMNS, f"One GPS iteration, 10 conditions, T = 50, n = 4 ({plat})",
                suffix="" if plat == "cpu" else f"_{plat}",
                note="The parts are separate programs, so they need not add up to the whole. peak_gb: "
                     "the device's peak memory in use so far in the process (GPU only). The rig's "
                     "loops unrolled as named, else by make_rig's default for the platform."))
    print(machine())


if __name__ == "__main__":
    main()
