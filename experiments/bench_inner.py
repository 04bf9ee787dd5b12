"""The pieces of one inner step of GPS (all conditions, K seeds vmapped), timed apart: the
legacy rule's iLQG step, the policy fit's training set (centres, then the samples around
them), the fit with 1 and with its default Adam steps, and the samples' normal draws alone (in
sample_dtype and in the other precision).

    python experiments/bench_inner.py [--seeds 8] [--repeats 5]

On the init state, as bench_gps. Each piece is its own program, so they need not add up.
Writes benchmarks/gps_inner[_<platform>].json and .md (BENCHMARKS.md, "GPS iteration").
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib

import gpsjax  # noqa: F401
import jax

from bench_common import machine, time_call, write
from gpsjax.config import RigConfig, TaskConfig
from gpsjax.gps import GPSConfig, make_gps
from gpsjax.gps.state import newest_rollouts
from gpsjax.policy import fit as pf
from gpsjax.tasks.pouring import make_pouring

improve = importlib.import_module("gpsjax.gps.improve")  # the module (gpsjax.gps.improve is a function)
COLUMNS = ["piece", "seeds", "compile_s", "run_s"]


def pieces(cfg: GPSConfig, K: int):
    """[(name, fn, args)] of one inner step's parts on K seeds' init state."""
    prob = make_pouring(RigConfig(), TaskConfig(), cfg).problem
    g = make_gps(prob, cfg)
    state = jax.jit(jax.vmap(g.init))(jax.random.split(jax.random.PRNGKey(0), K))
    key = jax.random.split(jax.random.PRNGKey(1), K)
    dyn = jax.jit(jax.vmap(g.fit_dynamics))(state, key)[0]
    pi_of = lambda s: (lambda x, t: prob.policy.apply(s.params, x))

    def eta(s, d):
        step = lambda d, tr, lam, e: improve._eta_step(prob, cfg, pi_of(s), pi_of(s), d, tr, lam, e)
        return jax.vmap(step)(d, s.nominal, s.lam, s.eta)

    traj, ctrl, _ = jax.jit(jax.vmap(eta))(state, dyn)
    visited = lambda s: newest_rollouts(s.X, s.count, cfg.policy_rollouts)[:, :, :-1]
    old = lambda s: pi_of(s) if cfg.relative_labels else None
    centres = lambda s, tr, c: improve.controller_training_points(tr, c, visited(s), prob.max_command, old(s))
    tset = lambda s, tr, c, k: pf.training_set(s.params, *centres(s, tr, c)[:3], k, cfg.policy_fit)

    def fit(n):
        pc = dataclasses.replace(cfg.policy_fit, num_steps=n)
        return lambda s, tr, c, k: improve.fit_policy_step(s.params, s.opt_state, tr, c, visited(s), k, pc,
                                                           prob.max_command, old(s))

    S, n = cfg.policy_fit.samples_per_point, cfg.policy_fit.num_steps
    draws = lambda dtype: lambda s, tr, c, k: jax.random.normal(
        k, centres(s, tr, c)[0].shape[:2] + (S,) + traj.X.shape[-1:], dtype)
    other = "float32" if cfg.policy_fit.sample_dtype == "float64" else "float64"
    args = (state, traj, ctrl, key)
    return [("iLQG step, legacy rule (every condition)", eta, (state, dyn)),
            ("training centres", centres, args[:3]),
            ("training set (centres + samples)", tset, args),
            (f"the samples' normal draws alone ({cfg.policy_fit.sample_dtype})", draws(cfg.policy_fit.sample_dtype), args),
            (f"the same draws in {other} (policy_fit.sample_dtype={other!r})", draws(other), args),
            ("policy fit, 1 Adam step", fit(1), args),
            (f"policy fit, {n} Adam steps", fit(n), args)]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--repeats", type=int, default=5)
    a = p.parse_args()
    rows = []
    for name, fn, args in pieces(GPSConfig(), a.seeds):
        c, r = time_call(jax.jit(jax.vmap(fn)), *args, repeats=a.repeats)
        rows.append({"piece": name, "seeds": a.seeds, "compile_s": c, "run_s": r})
        print(rows[-1], flush=True)
    plat = jax.devices()[0].platform
    print(write("gps_inner", rows, COLUMNS, f"One inner step's pieces ({plat})",
                suffix="" if plat == "cpu" else f"_{plat}",
                note="Each piece is a separate program, so they need not add up."))
    print(machine())


if __name__ == "__main__":
    main()
