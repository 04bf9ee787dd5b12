"""How many backward passes iLQG's regularization needs, lane by lane, in GPS iterations from
the init state (the defaults, 2 eval draws): per inner step, the histogram of tries over the
seeds x conditions lanes and how many failed them all.

    python experiments/ilqg_tries.py [--seeds 128] [--iterations 1]

(2026-12-22: at 128 seeds on the CPU and 1,024 on an H100, in the first iteration about 1 % of
the lanes needed more than one pass and 0.7 % failed all 12, at every inner step:
benchmarks/gpu_2026-12-22_h100/diag_tries_head.txt.)
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np

import gpsjax  # noqa: F401
from bench_gps import _gps, configs_of
from gpsjax.control import ilqg

CALLS = []


def _record(tries, ok):
    CALLS.append((np.asarray(tries).ravel(), np.asarray(ok).ravel()))
    return np.zeros(np.shape(tries), np.float32)


def _backward_pass_recorded(original):
    def bp(*args, **kwargs):
        r = original(*args, **kwargs)
        z = jax.pure_callback(_record, jax.ShapeDtypeStruct((), jnp.float32), r.tries, r.ok,
                              vmap_method="expand_dims")
        return r.replace(k=r.k + z.astype(r.k.dtype))  # (used, so that the callback stays)
    return bp


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=128)
    p.add_argument("--iterations", type=int, default=1)
    a = p.parse_args()
    ilqg.backward_pass = _backward_pass_recorded(ilqg.backward_pass)
    rig_cfg, cfg = configs_of(["gps.eval_draws=2"])
    g = _gps(cfg, None, rig_cfg)
    state = jax.jit(jax.vmap(g.init))(jax.random.split(jax.random.PRNGKey(0), a.seeds))
    it = jax.jit(jax.vmap(g.iteration))
    for i in range(a.iterations):
        CALLS.clear()
        out = jax.block_until_ready(it(state))
        state = out[0] if isinstance(out, tuple) else out
        print(f"iteration {i}: {len(CALLS)} calls of backward_pass (one an inner step), each on {a.seeds} x 10 lanes")
        for tries, ok in CALLS:
            print(f"  tries 1..max: {np.bincount(tries)[1:].tolist()}; failed every try: {int((~ok).sum())}")


if __name__ == "__main__":
    main()
