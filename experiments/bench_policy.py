"""Benchmark of the policy fit at the paper's sizes: 10 conditions x T=50 x dx=16, du=1.

Each row: compile time (first call minus a run) and run time (median of repeated
``block_until_ready`` calls) of one jitted program. The data are a linear task
(one global linear controller u = a + B x over states spread like the rig's), so
the note can say how well the default settings fit it: the held-out error after
the 10 warm-started fits of one GPS iteration.

    python experiments/bench_policy.py [--quick]
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np

import gpsjax  # noqa: F401  (float64)
import jax

from bench_common import timed, write
from gpsjax.policy import PolicyFitConfig, fit_policy, init_opt_state, init_policy, policy_apply

N_COND, T, DX, DU = 10, 50, 16, 1
LO = np.array([0.0, 0.0, -5.0, 200.0] * 4)
HI = np.array([np.pi, 300.0, 5.0, 400.0] * 4)


def make_problem(seed=0):
    rng = np.random.default_rng(seed)
    X_hat = rng.uniform(LO, HI, (N_COND, T, DX))
    B = rng.standard_normal((DU, DX)) / (HI - LO)
    a = rng.standard_normal(DU)
    U_hat = a + X_hat @ B.T
    K = np.broadcast_to(B, (N_COND, T, DU, DX)).copy()
    A = rng.standard_normal((N_COND, T, DU, DU))
    prec = np.einsum("ntij,ntkj->ntik", A, A) + np.eye(DU)
    return rng, X_hat, U_hat, K, prec, a, B


def _row(case, shape, compile_s, run_s, note=""):
    return dict(case=case, shape=shape, compile_s=compile_s, run_ms=1e3 * run_s, note=note)


def held_out_error(rng, params, X_hat, a, B, scale):
    x = (X_hat[:, :, None] + scale * rng.standard_normal((N_COND, T, 20, DX))).reshape(-1, DX)
    u = a + x @ B.T
    return float(np.sqrt(np.mean((np.asarray(policy_apply(params, x)) - u) ** 2) / np.var(u)))


def run(quick: bool = False) -> list[dict]:
    reps = 3 if quick else 10
    rng, X_hat, U_hat, K, prec, a, B = make_problem()
    base = PolicyFitConfig()
    if quick:
        base = dataclasses.replace(base, num_steps=20)
    S = base.samples_per_point
    shape = f"{N_COND} cond x T={T} x (S+1={S + 1}) points, dx={DX}, du={DU}"
    params = init_policy(jax.random.key(0), X_hat, U_hat)
    key = jax.random.key(1)
    rows = []

    cases = [
        ("fit_policy, default config (Adam, minibatches of 1024)", base, None),
        ("fit_policy, default, precision-weighted", dataclasses.replace(base, use_precision=True), prec),
        ("fit_policy, Adam, minibatches of 256", dataclasses.replace(base, batch_size=256), None),
        ("fit_policy, Adam, full batch", dataclasses.replace(base, batch_size=None), None),
    ]
    for name, cfg, P in cases:
        fit = jax.jit(fit_policy, static_argnames="config")
        opt = init_opt_state(params, cfg)
        args = (params, opt, X_hat, U_hat, K, key, cfg, P)
        _, comp, t = timed(fit, *args, repeats=reps)
        note = f"{cfg.num_steps} steps, {1e6 * t / cfg.num_steps:.0f} us/step"
        # one GPS iteration's policy work: 10 warm-started fits on fresh samples
        p, s = params, opt
        for i in range(10):
            p, s, m = fit(p, s, X_hat, U_hat, K, jax.random.key(100 + i), cfg, P)
        err = held_out_error(rng, p, X_hat, a, B, cfg.sample_scale * np.asarray(params.x_std))
        note += f"; after 10 warm-started fits: held-out rel. error {err:.2%}"
        rows.append(_row(name, shape, comp, t, note))

    n_seeds = 4
    keys = jax.random.split(jax.random.key(2), n_seeds)
    seeds = jax.vmap(lambda k: init_policy(k, X_hat, U_hat))(keys)
    opts = jax.vmap(lambda p: init_opt_state(p, base))(seeds)
    vfit = jax.jit(jax.vmap(fit_policy, in_axes=(0, 0, None, None, None, 0, None)), static_argnums=6)
    _, comp, t = timed(vfit, seeds, opts, X_hat, U_hat, K, keys, base, repeats=reps)
    rows.append(_row(f"fit_policy vmapped over {n_seeds} seeds", shape, comp, t, f"{base.num_steps} steps"))

    apply = jax.jit(jax.vmap(policy_apply, (None, 0)))
    x = X_hat.reshape(-1, DX)
    _, comp, t = timed(apply, params, x, repeats=10 * reps)
    rows.append(_row("policy_apply (jit, vmap over states)", f"{x.shape[0]} states, dx={DX}", comp, t))
    return rows


def main():
    rows = run(quick="--quick" in sys.argv)
    print(write("policy", rows, ["case", "shape", "compile_s", "run_ms", "note"],
                "Policy fit (gated ReLU, Adam; float64; compile = first call minus a run, "
                "run = median of repeated calls)"))


if __name__ == "__main__":
    main()
