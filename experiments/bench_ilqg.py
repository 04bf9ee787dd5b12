"""Benchmark: one iLQG backward + forward pass, 10 conditions x T = 50 x dx = 16, du = 1.

JAX (jit of vmap over conditions) beside a float64 NumPy reference (a loop over
conditions and timesteps, same equations), plus the whole ilqg_step (cost
expansion by autodiff with the policy term, backward pass, 7-alpha line
search). Compile time (first call) and run time (median of repeated
block_until_ready calls) are reported apart.

    python experiments/bench_ilqg.py [--quick]
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

import gpsjax  # noqa: F401  (float64)
import jax
import jax.numpy as jnp

from gpsjax.control.controller import Trajectory
from gpsjax.control.cost import PouringCost, make_pouring_cost, quadratize
from gpsjax.control.ilqg import ILQGConfig, backward_pass, forward_pass, ilqg_step
from gpsjax.dynamics.linear_gaussian import LinearGaussianDynamics

N_COND, T, N_HIST, DU = 10, 50, 4, 1
DX = 4 * N_HIST


def make_problem(seed=0):
    """Random pouring-sized problems: dynamics, nominal trajectories, policy params (batched over conditions)."""
    rng = np.random.default_rng(seed)
    F = np.zeros((N_COND, T, DX, DX + DU))
    F[..., :DX] = np.eye(DX) + 0.02 * rng.standard_normal((N_COND, T, DX, DX))
    F[..., DX:] = rng.standard_normal((N_COND, T, DX, DU))
    f = rng.standard_normal((N_COND, T, DX))
    x0 = np.tile(np.r_[0.0, 100.0, 0.0, 300.0], N_HIST)[None] + rng.standard_normal((N_COND, DX))
    X = x0[:, None] + rng.standard_normal((N_COND, T + 1, DX))
    U = 0.1 * rng.standard_normal((N_COND, T, DU))
    dyn = LinearGaussianDynamics(
        F=jnp.asarray(F), f=jnp.asarray(f), Sigma=jnp.tile(jnp.eye(DX), (N_COND, T, 1, 1)),
        x0_mean=jnp.asarray(x0), x0_cov=jnp.tile(jnp.eye(DX), (N_COND, 1, 1)),
    )
    W1 = jnp.asarray(rng.standard_normal((DX, DX)) / DX)
    W2 = jnp.asarray(rng.standard_normal((DU, DX)) / DX)
    return dyn, Trajectory(X=jnp.asarray(X), U=jnp.asarray(U)), (W1, W2)


def numpy_backward_forward(F, f, x0, X, U, l, lx, lu, lxx, luu, lux):
    """Reference: deviation-form iLQG backward pass with defects, then the alpha = 1 forward pass."""
    Tn, dx = f.shape
    du = U.shape[1]
    K = np.zeros((Tn, du, dx))
    k = np.zeros((Tn, du))
    Vx, Vxx = lx[Tn].copy(), lxx[Tn].copy()
    for t in reversed(range(Tn)):
        Fx, Fu = F[t][:, :dx], F[t][:, dx:]
        d = F[t] @ np.concatenate([X[t], U[t]]) + f[t] - X[t + 1]
        g = Vx + Vxx @ d
        Qx, Qu = lx[t] + Fx.T @ g, lu[t] + Fu.T @ g
        Qxx = lxx[t] + Fx.T @ Vxx @ Fx
        Quu = luu[t] + Fu.T @ Vxx @ Fu
        Qux = lux[t] + Fu.T @ Vxx @ Fx
        L = np.linalg.cholesky(Quu)
        sol = -np.linalg.solve(L.T, np.linalg.solve(L, np.concatenate([Qu[:, None], Qux], axis=1)))
        k[t], K[t] = sol[:, 0], sol[:, 1:]
        Vx = Qx + K[t].T @ Quu @ k[t] + K[t].T @ Qu + Qux.T @ k[t]
        Vxx = Qxx + K[t].T @ Quu @ K[t] + K[t].T @ Qux + Qux.T @ K[t]
        Vxx = 0.5 * (Vxx + Vxx.T)
    Xn = np.zeros_like(X)
    Un = np.zeros_like(U)
    Xn[0] = x0
    for t in range(Tn):
        Un[t] = U[t] + k[t] + K[t] @ (Xn[t] - X[t])
        Xn[t + 1] = F[t] @ np.concatenate([Xn[t], Un[t]]) + f[t]
    return K, k, Xn, Un


def _time(fn, args, reps):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    runs = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    return out, first, statistics.median(runs)


def run(quick: bool = False) -> list[dict]:
    reps = 5 if quick else 30
    dyn, traj, (W1, W2) = make_problem()
    cost = make_pouring_cost(PouringCost(), T)
    pi = lambda x, t: W2 @ (jax.nn.relu(W1 @ x) * x)  # the gated ReLU policy's shape
    qc = jax.jit(jax.vmap(lambda X, U: quadratize(cost, X, U)))(traj.X, traj.U)
    shape = f"{N_COND} cond x T={T} x dx={DX}, du={DU}"
    rows = []

    def bf(d, q, tr):
        bp = backward_pass(d, q)
        return bp.K, bp.k, forward_pass(d, tr, bp.K, bp.k, 1.0), bp.ok

    (K, k, new, ok), first, med = _time(jax.jit(jax.vmap(bf)), (dyn, qc, traj), reps)
    assert bool(jnp.all(ok))
    rows.append(dict(name="jax backward+forward (jit, vmap over conditions)", shape=shape,
                     compile_s=first - med, first_call_s=first, run_ms=1e3 * med))

    npa = lambda a: np.asarray(a)
    args = [tuple(npa(a[i]) for a in (dyn.F, dyn.f, dyn.x0_mean, traj.X, traj.U, qc.l, qc.lx, qc.lu, qc.lxx, qc.luu, qc.lux))
            for i in range(N_COND)]
    runs = []
    for _ in range(max(3, reps // 5)):
        t0 = time.perf_counter()
        ref = [numpy_backward_forward(*a) for a in args]
        runs.append(time.perf_counter() - t0)
    diff = max(
        max(np.max(np.abs(r[0] - npa(K[i]))) / max(1.0, np.max(np.abs(r[0]))),
            np.max(np.abs(r[2] - npa(new.X[i]))) / max(1.0, np.max(np.abs(r[2]))))
        for i, r in enumerate(ref)
    )
    rows.append(dict(name="numpy backward+forward (loop over conditions)", shape=shape,
                     compile_s=0.0, first_call_s=runs[0], run_ms=1e3 * statistics.median(runs),
                     max_rel_diff_vs_jax=float(diff)))

    cfg = ILQGConfig()
    step = jax.jit(jax.vmap(lambda d, tr: ilqg_step(d, cost, tr, policy=pi, lam=1.0, config=cfg)))
    (_, _, info), first, med = _time(step, (dyn, traj), reps)
    assert bool(jnp.all(info["ok"]))
    rows.append(dict(name=f"jax ilqg_step (quadratize l*, backward, {len(cfg.alphas)}-alpha line search)",
                     shape=shape, compile_s=first - med, first_call_s=first, run_ms=1e3 * med))
    return rows


def machine() -> dict:
    return dict(processor=platform.processor() or platform.machine(), cpu_count=os.cpu_count(),
                devices=[str(d) for d in jax.devices()], jax=jax.__version__, python=platform.python_version())


def main():
    quick = "--quick" in sys.argv
    rows = run(quick=quick)
    m = machine()
    hdr = "| case | shape | compile (s) | run (ms) | note |\n|---|---|---|---|---|\n"
    lines = []
    for r in rows:
        note = f"max rel. diff vs JAX {r['max_rel_diff_vs_jax']:.1e}" if "max_rel_diff_vs_jax" in r else ""
        comp = f"{r['compile_s']:.2f}" if r["compile_s"] else "-"
        lines.append(f"| {r['name']} | {r['shape']} | {comp} | {r['run_ms']:.2f} | {note} |")
    table = hdr + "\n".join(lines) + "\n"
    print(table)
    out = Path(__file__).resolve().parents[1] / "benchmarks"
    out.mkdir(exist_ok=True)
    (out / "ilqg.json").write_text(json.dumps(dict(machine=m, quick=quick, rows=rows), indent=2) + "\n")
    desc = f"{m['processor']}, {m['cpu_count']} CPUs, devices {', '.join(m['devices'])}, jax {m['jax']}"
    (out / "ilqg.md").write_text(
        "### iLQG (one backward + forward pass)\n\n"
        f"Machine: {desc}. float64. Compile = first call minus a run; run = median of repeated calls.\n\n" + table
    )


if __name__ == "__main__":
    main()
