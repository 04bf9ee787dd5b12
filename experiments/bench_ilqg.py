"""Benchmark: one iLQG backward + forward pass, 10 conditions x T = 50 x dx = 16, du = 1.

JAX (jit of vmap over conditions) beside a float64 NumPy reference (a loop over
conditions and timesteps, same equations), plus the whole ilqg_step (cost
expansion by autodiff with the policy term, backward pass, 7-alpha line
search). Compile time (first call) and run time (median of repeated
block_until_ready calls) are reported apart.

    python experiments/bench_ilqg.py [--quick]
"""

from __future__ import annotations

import statistics
import sys
import time

import numpy as np

import gpsjax  # noqa: F401  (float64)
import jax
import jax.numpy as jnp

from bench_common import timed, write
from gpsjax.control.controller import Trajectory
from gpsjax.config import PouringCost
from gpsjax.control.cost import quadratize
from gpsjax.tasks.cost import make_pouring_cost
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

    (K, k, new, ok), comp, med = timed(jax.jit(jax.vmap(bf)), dyn, qc, traj, repeats=reps)
    assert bool(jnp.all(ok))
    rows.append(dict(case="jax backward+forward (jit, vmap over conditions)", shape=shape,
                     compile_s=comp, run_ms=1e3 * med, note=""))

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
    rows.append(dict(case="numpy backward+forward (loop over conditions)", shape=shape,
                     compile_s="-", run_ms=1e3 * statistics.median(runs),
                     max_rel_diff_vs_jax=float(diff), note=f"max rel. diff vs JAX {diff:.1e}"))

    cfg = ILQGConfig()
    step = jax.jit(jax.vmap(lambda d, tr: ilqg_step(d, cost, tr, policy=pi, lam=1.0, config=cfg)))
    (_, _, info), comp, med = timed(step, dyn, traj, repeats=reps)
    assert bool(jnp.all(info["ok"]))
    rows.append(dict(case=f"jax ilqg_step (quadratize l*, backward, {len(cfg.alphas)}-alpha line search)",
                     shape=shape, compile_s=comp, run_ms=1e3 * med, note=""))
    return rows


def main():
    rows = run(quick="--quick" in sys.argv)
    print(write("ilqg", rows, ["case", "shape", "compile_s", "run_ms", "note"],
                "iLQG (one backward + forward pass; float64; compile = first call minus a run, "
                "run = median of repeated calls)"))


if __name__ == "__main__":
    main()
