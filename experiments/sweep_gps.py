"""Sweep GPS's policy-term weight lam and initial trust-region weight eta, with seeds, in one program.

    python experiments/sweep_gps.py --iterations 20 --lams 10,100,1000 --etas 100 --seeds 2

Every (lam, eta, seed) combination is one vmapped lane of the same compiled iteration,
so a sweep costs one compile; on a GPU the lanes run side by side. Prints the mean and
max |error| per iteration for each combination and writes --out (runs/sweep.json).
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import gpsjax  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np

from gpsjax.config import RigConfig, TaskConfig
from gpsjax.experiment import apply_overrides, run_loop
from gpsjax.gps import GPSConfig, make_gps
from gpsjax.tasks.pouring import make_pouring


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--iterations", type=int, default=20)
    p.add_argument("--lams", default="1,100")
    p.add_argument("--etas", default="100")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--out", default="runs/sweep.json")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field as pour.py's --set does (repeatable)")
    a = p.parse_args()
    lams = [float(v) for v in a.lams.split(",")]
    etas = [float(v) for v in a.etas.split(",")]
    combos = list(itertools.product(lams, etas, range(a.seeds)))
    rc, tc, cfg = apply_overrides(RigConfig(), TaskConfig(), GPSConfig(), a.overrides)
    init, iteration, *_ = make_gps(make_pouring(rc, tc, cfg).problem, cfg)
    keys = jnp.stack([jax.random.PRNGKey(s) for _, _, s in combos])
    L = jnp.array([c[0] for c in combos])
    E = jnp.array([c[1] for c in combos])
    t0 = time.time()
    st = jax.jit(jax.vmap(init))(keys, L, E)
    it = jax.jit(jax.vmap(iteration))
    jax.block_until_ready(st)
    print(f"init {time.time() - t0:.1f}s", flush=True)
    hist = []

    def progress_fn(i, state, metrics, wall_s):
        e = np.asarray(metrics["errors_g"])
        hist.append(e.tolist())
        print(f"iter {i} {wall_s:.1f}s " + " ".join(
            f"[{l:g},{et:g},{s}]{np.abs(e[j]).mean():.0f}/{np.abs(e[j]).max():.0f}"
            for j, (l, et, s) in enumerate(combos)), flush=True)

    synced = lambda state: jax.block_until_ready(it(state))  # wall_s: the iteration's own time
    run_loop(synced, st, range(1, a.iterations + 1), progress_fn)  # the experiment's loop
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps({"combos": combos, "errors": hist}))


if __name__ == "__main__":
    main()
