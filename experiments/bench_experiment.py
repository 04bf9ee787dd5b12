"""Benchmark of the experiment runner: compile vs run, and what the loop around the
jitted GPS iteration costs (orbax checkpoint, results files) per iteration.

    python experiments/bench_experiment.py [--quick]

Rows: the tests' tiny configuration (T = 10, 3 conditions) for 1 and 2 seeds, and
(not with --quick) the paper's defaults (T = 50, 10 conditions) for 1 seed.
compile_s: trace + lower + compile of init and iteration (no persistent cache);
eval_compile_s: of the generalization rollouts (50 fills); iteration_s: median wall
time of a GPS iteration (each of `its` iterations is a different one, the state
moves on); checkpoint_s: orbax save of the state + history, until written;
restore_s: restoring it; files_s: results.json + errors.csv (atomic writes).
"""

from __future__ import annotations

import dataclasses
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "notebooks"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import gpsjax  # noqa: E402,F401
from bench_common import write  # noqa: E402
from gpsjax import experiment as ex  # noqa: E402
from notebook_utils import gps_configs  # noqa: E402

TINY = gps_configs(small=True)  # the test suite's and the notebooks' tiny configuration
DEFAULT = gps_configs(small=False)
EVAL = 50

COLUMNS = ["config", "seeds", "compile_s", "eval_compile_s", "init_s", "iteration_s", "checkpoint_s",
           "restore_s", "files_s", "state_MB"]


def bench(name: str, cfgs, seeds: int, its: int) -> dict:
    rig, task, gps = cfgs
    progs = ex.build_programs(rig, task, gps, seeds)
    evaluate, t_eval = progs.evaluate(EVAL)
    t0 = time.perf_counter()
    state = jax.block_until_ready(progs.init(ex.seed_keys(0, seeds)))
    t_init = time.perf_counter() - t0
    config = ex.experiment_config(rig, task, gps, iterations=its, seeds=seeds, seed=0, eval_fills=EVAL)
    results = {"config": config, "fills_g": task.fills.tolist(), "iterations": [],
               "timing": {"compile_s": progs.compile_s, "run_s": 0.0}}
    walls, saves, files = [], [], []
    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        mngr = ex._manager(out / "checkpoints", 3)
        for i in range(1, its + 1):
            t0 = time.perf_counter()
            state, m = progs.iteration(state)
            m = jax.device_get(m)
            walls.append(time.perf_counter() - t0)
            results["iterations"].append(ex.iteration_row(i, m, walls[-1]))
            t0 = time.perf_counter()
            ex._save(mngr, i, state, {"rows": results["iterations"], "timing": results["timing"]})
            mngr.wait_until_finished()
            saves.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            results["summary"] = ex.summarize(results)
            ex.write_outputs(out, results)
            files.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        restored, _ = ex._restore(mngr, its, progs.state_shape)
        jax.block_until_ready(restored)
        t_restore = time.perf_counter() - t0
        mngr.close()
    same = all(bool(jnp.array_equal(a, b)) for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(restored)))
    assert same, "restored state differs"
    err = evaluate(state.params, jnp.asarray(ex.eval_fill_values(task, EVAL)),
                   jnp.stack([jax.random.PRNGKey(k) for k in range(seeds)]))
    jax.block_until_ready(err)
    nbytes = sum(np.asarray(x).nbytes for x in jax.tree.leaves(state))
    T, N = task.horizon, task.num_conditions
    return {"config": f"{name} (T={T}, N={N}, n={gps.history})", "seeds": seeds,
            "compile_s": progs.compile_s, "eval_compile_s": t_eval, "init_s": t_init,
            "iteration_s": statistics.median(walls), "checkpoint_s": statistics.median(saves),
            "restore_s": t_restore, "files_s": statistics.median(files), "state_MB": nbytes / 2**20,
            "iterations_timed": its}


def run(quick: bool = False) -> list[dict]:
    cases = [("tiny", TINY, 1, 3), ("tiny", TINY, 2, 3)]
    if not quick:
        cases.append(("defaults", DEFAULT, 1, 3))
    rows = []
    for name, cfgs, seeds, its in cases:
        rows.append(bench(name, cfgs, seeds, its))
        print(rows[-1], flush=True)
    return rows


if __name__ == "__main__":
    quick = "--quick" in sys.argv
    rows = run(quick=quick)
    md = write("experiment", rows, COLUMNS,
               "Experiment runner: compile vs run, checkpoint and file overhead per iteration",
               suffix="_quick" if quick else "")
    print(md)
