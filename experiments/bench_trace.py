"""Tracing time, old code against new: what a process spends before XLA sees a program.

    python experiments/bench_trace.py --baseline-commit 269a9e7 [--repeats 3] [--rounds 1] [--compile] [--name trace]

The persistent compilation cache stores compiled programs, not traces: every process (a
second `make pour`, each test worker, the CLI children of the tests, a notebook kernel)
traces and lowers its programs again. Measured in a fresh subprocess per tree (PYTHONPATH
set to that tree, as bench_speed.py does), each number the median of --repeats, and of
--rounds such subprocesses a tree, the trees' order alternating round by round:

- a rollout of the default rig (10 lanes, a linear policy) under 1, 2 and 3 levels of
  jax.vmap (`jax.make_jaxpr`): the rig is most of every program's trace;
- the default configuration's GPS init (1 seed, vmapped) and iteration: `jax.jit(...).trace`
  and `.lower()`, as gpsjax.experiment.programs does before compiling;
- with --compile, the iteration of each step rule (the default "legacy" and "kl"): the lowered
  program's StableHLO op count and XLA's compile of it with the compilation cache off, once a
  subprocess.

Writes benchmarks/<name>.{json,md} (default trace).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from bench_common import write  # noqa: E402
from bench_speed import _env  # noqa: E402


def _worker(repeats: int, compile_: bool = False) -> dict:
    """In the subprocess: the trace times of the gpsjax on PYTHONPATH."""
    import jax
    import jax.numpy as jnp

    import gpsjax  # noqa: F401  (float64)
    from gpsjax.config import RigConfig, TaskConfig
    from gpsjax.gps import GPSConfig
    from gpsjax.rig.rig import make_rig, rollout
    from gpsjax import sharding as sh
    from gpsjax.experiment import programs

    getattr(gpsjax, "tune_gc", lambda: None)()  # as the CLI does (a tree before it: Python's default)
    rig = make_rig()
    policy = lambda c, s, t, k: (c, -0.1 * s[:1])
    one = lambda f, k: rollout(rig, policy, jnp.zeros(()), f, k).error
    fills, keys = jnp.full((10,), 300.0), jax.random.split(jax.random.PRNGKey(0), 10)
    jax.make_jaxpr(one)(300.0, keys[0])  # JAX's own first-use costs, not the rig's
    out = {}
    for levels in (1, 2, 3):
        fn, f, k = one, fills, keys
        for _ in range(levels):
            fn = jax.vmap(fn)
        for _ in range(levels - 1):
            f, k = f[None], k[None]
        times = []
        for _ in range(repeats):
            g = lambda *a, fn=fn: fn(*a)  # a new function each time: no trace cache
            t0 = time.perf_counter()
            jax.make_jaxpr(g)(f, k)
            times.append(time.perf_counter() - t0)
        out[f"rollout_vmap{levels}_s"] = statistics.median(times)

    rows = {"init_trace_s": [], "iteration_trace_s": [], "iteration_lower_s": []}
    for _ in range(repeats):
        programs._gps.cache_clear()
        t0 = time.perf_counter()  # the runner's one-seed programs (programs._init_entry's, ...)
        gps = programs._gps(RigConfig(), TaskConfig(), GPSConfig())
        state = jax.jit(sh.over_seeds(gps.init)).trace(programs._keys_shape(1)).out_info
        t1 = time.perf_counter()
        traced = jax.jit(sh.over_seeds(gps.iteration)).trace(state)
        t2 = time.perf_counter()
        traced.lower()
        t3 = time.perf_counter()
        for name, v in zip(rows, (t1 - t0, t2 - t1, t3 - t2)):
            rows[name].append(v)
    out.update({k: statistics.median(v) for k, v in rows.items()})
    if compile_:  # the size of each step rule's program and XLA's compile of it, once (no cache)
        import re

        jax.config.update("jax_enable_compilation_cache", False)
        for rule in ("legacy", "kl"):
            gps = programs._gps(RigConfig(), TaskConfig(), GPSConfig(step_rule=rule))
            state = jax.jit(sh.over_seeds(gps.init)).trace(programs._keys_shape(1)).out_info
            lowered = jax.jit(sh.over_seeds(gps.iteration)).trace(state).lower()
            out[f"{rule}_ops"] = len(re.findall(r"\bstablehlo\.", lowered.as_text()))
            t0 = time.perf_counter()
            lowered.compile()
            out[f"{rule}_compile_s"] = time.perf_counter() - t0
    return out


LABELS = {"rollout_vmap1_s": "rig rollout, 10 lanes, 1 vmap (make_jaxpr)",
          "rollout_vmap2_s": "the same under 2 vmaps",
          "rollout_vmap3_s": "the same under 3 vmaps",
          "init_trace_s": "GPS init, defaults, 1 seed: trace",
          "iteration_trace_s": "GPS iteration, defaults, 1 seed: trace",
          "iteration_lower_s": "GPS iteration: lower to StableHLO"}
# with --compile (once a subprocess; ops are counts, not seconds)
COMPILE_LABELS = {"legacy_ops": "GPS iteration, defaults: StableHLO ops (count)",
                  "legacy_compile_s": "GPS iteration, defaults: XLA compile (no cache)",
                  "kl_ops": "GPS iteration, step_rule='kl': StableHLO ops (count)",
                  "kl_compile_s": "GPS iteration, step_rule='kl': XLA compile (no cache)"}


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        print(json.dumps(_worker(int(sys.argv[2]), "--compile" in sys.argv)), flush=True)
        return
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", type=Path, help="the old code's tree (none: new only)")
    p.add_argument("--baseline-commit", help="or a commit of this repository (a temporary worktree)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--rounds", type=int, default=1, help="subprocesses a tree, alternating old and new")
    p.add_argument("--compile", action="store_true",
                   help="also each step rule's iteration: its StableHLO op count and XLA's compile of it")
    p.add_argument("--name", default="trace", help="benchmarks/<name>.{json,md}")
    p.add_argument("--note", default="")
    a = p.parse_args()
    if a.repeats < 1 or a.rounds < 1:
        p.error(f"--repeats {a.repeats} and --rounds {a.rounds}: must be >= 1")
    trees = {"new": HERE.parent}
    tmp = None
    if a.baseline_commit:
        tmp = tempfile.mkdtemp()
        subprocess.run(["git", "-C", str(HERE.parent), "worktree", "add", "--detach", tmp, a.baseline_commit],
                       check=True, capture_output=True)
        trees["old"] = Path(tmp)
    elif a.baseline:
        trees["old"] = a.baseline
    try:
        runs = {name: [] for name in trees}
        for k in range(a.rounds):
            for name in (list(trees) if k % 2 == 0 else list(trees)[::-1]):
                cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(a.repeats)] + (
                    ["--compile"] if a.compile else [])
                r = subprocess.run(cmd, env=_env(trees[name]), capture_output=True, text=True, timeout=1800)
                lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
                if r.returncode or not lines:
                    raise SystemExit(f"the worker on {trees[name]} failed:\n{r.stderr[-4000:]}")
                runs[name].append(json.loads(lines[-1]))
        labels = {**LABELS, **(COMPILE_LABELS if a.compile else {})}
        got = {name: {key: statistics.median(r[key] for r in rs) for key in labels} for name, rs in runs.items()}
    finally:
        if tmp:
            subprocess.run(["git", "-C", str(HERE.parent), "worktree", "remove", "--force", tmp],
                           capture_output=True)
    rows = []
    for key, label in labels.items():
        row = {"measurement": label, "new_s": round(got["new"][key], 3)}
        if "old" in got:
            row.update(old_s=round(got["old"][key], 3), ratio=f"{got['old'][key] / got['new'][key]:.2f}x")
        rows.append(row)
    cols = ["measurement"] + (["old_s"] if "old" in got else []) + ["new_s"] + (["ratio"] if "old" in got else [])
    old = a.baseline_commit or (str(a.baseline) if a.baseline else None)
    note = (f"old = {old}, new = this tree; the median of {a.repeats} in a fresh subprocess, and of "
            f"{a.rounds} such subprocesses a tree (alternating). {a.note}").strip()
    print(write(a.name, rows, cols, "Tracing time: old code against new", note=note))


if __name__ == "__main__":
    main()
