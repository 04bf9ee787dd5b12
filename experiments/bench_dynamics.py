"""Benchmark of the learned-dynamics fit: 10 conditions x T = 50, dx = 16, du = 1.

For M = 1, 10, 40 rollouts per condition: the JAX fit of all conditions in one
jitted call (one mixture per condition, and one shared mixture), compile time
apart from run time, beside a float64 NumPy reference that fits each
condition's mixture by EM and loops over conditions and timesteps for the NIW
fits. The NumPy NIW fit is also run on the JAX mixture, and its largest
deviation from the JAX result is reported (the float64 check of the numerics).

    python experiments/bench_dynamics.py [--quick]

writes benchmarks/dynamics.json and benchmarks/dynamics.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.special import logsumexp

import gpsjax  # noqa: F401  (float64)
from gpsjax.dynamics import DynamicsConfig, fit_dynamics_all, fit_prior_gmm
from gpsjax.dynamics.niw import fit_dynamics_from_gmm

N_COND, T, N_STATE, HISTORY, DU = 10, 50, 4, 4, 1
# Rough units of the pouring state: radians, grams, grams per step, grams.
UNITS = np.array([1.0, 100.0, 5.0, 100.0])


def make_data(M: int, seed: int = 0):
    """Rollouts of a random stable time-varying 4-D system, history-augmented to dx = 16.

    -> X: [N, M, T+1, 16], U: [N, M, T, 1] in mixed units (radians beside grams).
    """
    rng = np.random.default_rng(seed)
    X = np.zeros((N_COND, M, T + 1 + HISTORY - 1, N_STATE))
    U = rng.normal(size=(N_COND, M, T, DU)) * 0.3
    for n in range(N_COND):
        A = 0.9 * np.eye(N_STATE) + 0.05 * rng.normal(size=(T, N_STATE, N_STATE))
        B = rng.normal(size=(T, N_STATE, DU))
        X[n, :, : HISTORY] = rng.normal(size=(M, 1, N_STATE))
        for t in range(T):
            s = HISTORY - 1 + t
            X[n, :, s + 1] = X[n, :, s] @ A[t].T + U[n, :, t] @ B[t].T + 0.01 * rng.normal(size=(M, N_STATE))
    X = X * UNITS
    # x_t = [s_t, s_{t-1}, s_{t-2}, s_{t-3}]
    aug = np.concatenate([X[:, :, HISTORY - 1 - k : HISTORY - 1 - k + T + 1] for k in range(HISTORY)], axis=-1)
    return aug, U


# ---------------------------------------------------------------- NumPy reference


def _np_logpdf(x, mean, cov):
    L = np.linalg.cholesky(cov)
    y = np.linalg.solve(L, (x - mean).T)
    return -0.5 * np.sum(y * y, 0) - np.sum(np.log(np.diag(L))) - 0.5 * len(mean) * np.log(2 * np.pi)


def np_fit_gmm(x, w, K, iters, ridge, min_spc, rng, kmeans_iters=10):
    """Float64 NumPy EM with the same choices as gpsjax.dynamics.fit_gmm (standardized, ridged)."""
    keep = w > 0
    x, w = x[keep], w[keep]
    W = w.sum()
    c = np.average(x, 0, weights=w)
    var = np.average((x - c) ** 2, 0, weights=w)
    s = np.where(var <= (1e-10 * np.maximum(np.abs(c), 1.0)) ** 2, 1.0, np.sqrt(var))
    z = (x - c) / s
    Ka = int(np.clip(np.floor(W / min_spc), 1, K)) if min_spc > 0 else K
    D = z.shape[1]
    centers = [z[rng.choice(len(z), p=w / W)]]
    for _ in range(1, Ka):
        d2 = np.min([np.sum((z - ce) ** 2, 1) for ce in centers], 0)
        p = w * d2
        p = p / p.sum() if p.sum() > 0 else w / W
        centers.append(z[rng.choice(len(z), p=p)])
    centers = np.array(centers)
    for _ in range(kmeans_iters):
        a = np.argmin(((z[:, None] - centers[None]) ** 2).sum(-1), 1)
        for k in range(Ka):
            if np.any(a == k):
                centers[k] = np.average(z[a == k], 0, weights=w[a == k])
    r = np.eye(Ka)[np.argmin(((z[:, None] - centers[None]) ** 2).sum(-1), 1)]
    gcov = np.cov(z.T, aweights=w, bias=True) + ridge * np.eye(D)
    for _ in range(iters):
        wr = w[:, None] * r
        Nk = wr.sum(0)
        pi, means, covs = Nk / W, np.zeros((Ka, D)), np.zeros((Ka, D, D))
        for k in range(Ka):
            if Nk[k] < 1e-3 * W / Ka:
                means[k], covs[k], pi[k] = z[rng.choice(len(z), p=w / W)], gcov, 1.0 / Ka
                continue
            means[k] = wr[:, k] @ z / Nk[k]
            d = z - means[k]
            covs[k] = (wr[:, k, None] * d).T @ d / Nk[k] + ridge * np.eye(D)
        pi = pi / pi.sum()
        logp = np.stack([_np_logpdf(z, means[k], covs[k]) for k in range(Ka)], 1) + np.log(pi)
        r = np.exp(logp - logsumexp(logp, 1, keepdims=True))
    return pi, c + means * s, covs * np.outer(s, s)


def np_niw(X, U, w, pi, means, covs, cfg):
    """Float64 NumPy per-timestep NIW fits of one condition, looping over t."""
    keep = w > 0
    X, U, w = X[keep], U[keep], w[keep]
    dx, du = X.shape[-1], U.shape[-1]
    p = dx + du
    Z = np.concatenate([X[:, :-1], U, X[:, 1:]], -1)
    pts, pw = Z.reshape(-1, Z.shape[-1]), np.repeat(w, Z.shape[1])
    c = np.average(pts, 0, weights=pw)
    var = np.average((pts - c) ** 2, 0, weights=pw)
    ridge = cfg.sigma_ridge * np.where(var <= (1e-10 * np.maximum(np.abs(c), 1.0)) ** 2, 1.0, var)
    live = pi > 0
    pi, means, covs = pi[live], means[live], covs[live]
    W = w.sum()
    F, f, S = [], [], []
    for t in range(Z.shape[1]):
        Zt = Z[:, t]
        lw = np.array([w @ _np_logpdf(Zt, means[k], covs[k]) for k in range(len(pi))])
        wk = np.exp(lw - logsumexp(lw))
        mu0 = wk @ means
        Phi = cfg.n0 * np.einsum("k,kde->de", wk, covs)
        mu_hat = np.average(Zt, 0, weights=w)
        d = Zt - mu_hat
        e = mu_hat - mu0
        mu = (cfg.m * mu0 + W * mu_hat) / (cfg.m + W)
        Sig = (Phi + (w[:, None] * d).T @ d + W * cfg.m / (W + cfg.m) * np.outer(e, e)) / (W + cfg.n0)
        Sig = Sig + np.diag(ridge)
        Ft = np.linalg.solve(Sig[:p, :p], Sig[:p, p:]).T
        F.append(Ft)
        f.append(mu[p:] - Ft @ mu[:p])
        S.append(Sig[p:, p:] - Ft @ Sig[:p, p:])
    return np.stack(F), np.stack(f), np.stack(S)


def np_fit_all(X, U, mask, cfg, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for n in range(X.shape[0]):
        w = mask[n].astype(float)
        Z = np.concatenate([X[n, :, :-1], U[n], X[n, :, 1:]], -1)
        pi, means, covs = np_fit_gmm(
            Z.reshape(-1, Z.shape[-1]), np.repeat(w, Z.shape[1]), cfg.num_components, cfg.em_iters,
            cfg.gmm_ridge, cfg.min_samples_per_component, rng, cfg.kmeans_iters,
        )
        out.append(np_niw(X[n], U[n], w, pi, means, covs, cfg))
    return out


# ---------------------------------------------------------------- timing


def _time(fn, repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        runs.append(time.perf_counter() - t0)
    return first, statistics.median(runs), min(runs)


def _niw_deviation(X, U, mask, cfg):
    """Largest relative deviation of JAX's NIW fits from NumPy's, on the same (JAX) mixture."""
    worst = 0.0
    for n in range(X.shape[0]):
        gmm, *_ = jax.jit(fit_prior_gmm, static_argnames="config")(X[n], U[n], mask[n], jax.random.key(n), config=cfg)
        dyn = jax.jit(fit_dynamics_from_gmm, static_argnames="config")(X[n], U[n], mask[n], gmm, config=cfg)
        ref = np_niw(X[n], U[n], mask[n].astype(float), *(np.asarray(a) for a in (gmm.weights, gmm.means, gmm.covs)), cfg)
        for got, want in zip((dyn.F, dyn.f, dyn.Sigma), ref):
            worst = max(worst, float(np.abs(np.asarray(got) - want).max() / np.abs(want).max()))
    return worst


def run(quick: bool = False) -> list[dict]:
    Ms = (1, 10) if quick else (1, 10, 40)
    repeats = 2 if quick else 3
    base = DynamicsConfig()
    rows = []
    for M in Ms:
        X, U = make_data(M)
        mask = np.ones((N_COND, M), bool)
        Xj, Uj, mj = jnp.asarray(X), jnp.asarray(U), jnp.asarray(mask)
        for shared in (False, True):
            cfg = dataclasses.replace(base, shared_prior=shared)
            f = jax.jit(fit_dynamics_all, static_argnames="config")
            first, med, best = _time(lambda: f(Xj, Uj, mj, jax.random.key(0), config=cfg), repeats)
            dyn = f(Xj, Uj, mj, jax.random.key(0), config=cfg)
            finite = all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree.leaves(dyn))
            rows.append(dict(
                impl=f"jax ({'shared' if shared else 'per-condition'} GMM)", M=M, N=N_COND, T=T, dx=16, du=DU,
                first_call_s=first, compile_s=first - med, run_s=med, run_min_s=best, finite=finite,
                load_avg_1min=os.getloadavg()[0],
            ))
        runs = []
        for _ in range(1 if quick or M > 10 else 2):  # the reference is slow; one or two runs
            t0 = time.perf_counter()
            np_fit_all(X, U, mask, base)
            runs.append(time.perf_counter() - t0)
        rows.append(dict(
            impl="numpy float64 reference (loops over conditions, t)", M=M, N=N_COND, T=T, dx=16, du=DU,
            first_call_s=runs[0], compile_s=0.0, run_s=statistics.median(runs), run_min_s=min(runs), finite=True,
            load_avg_1min=os.getloadavg()[0],
        ))
        rows[-3]["niw_max_rel_dev_vs_numpy"] = _niw_deviation(X[:2] if quick else X, U[:2] if quick else U, mask, base)
    return rows


def machine() -> dict:
    return dict(processor=platform.processor() or platform.machine(), cpu_count=os.cpu_count(),
                devices=[str(d) for d in jax.devices()], jax=jax.__version__)


def to_markdown(rows: list[dict], mach: dict) -> str:
    lines = [
        f"Dynamics fit, {N_COND} conditions x T = {T}, dx = 16, du = {DU}, default DynamicsConfig "
        f"(K = 8, 50 EM iterations). Machine: {mach['processor']}, {mach['cpu_count']} CPUs, {mach['devices']}.",
        "",
        "compile = first call (trace + compile + run) minus the median run. The CPU is shared with other "
        "work (1-minute load average in the last column), so run times vary; the minimum is the least disturbed.",
        "",
        "| M | implementation | compile (s) | run, median (s) | run, min (s) | NIW max rel. dev. vs NumPy | load |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        dev = r.get("niw_max_rel_dev_vs_numpy")
        lines.append(
            f"| {r['M']} | {r['impl']} | {r['compile_s']:.2f} | {r['run_s']:.3f} | {r['run_min_s']:.3f} | "
            f"{'' if dev is None else f'{dev:.1e}'} | {r['load_avg_1min']:.1f} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    rows = run(quick=args.quick)
    mach = machine()
    md = to_markdown(rows, mach)
    print(md)
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks")
    os.makedirs(root, exist_ok=True)
    with open(os.path.join(root, "dynamics.json"), "w") as fh:
        json.dump(dict(machine=mach, rows=rows), fh, indent=2)
    with open(os.path.join(root, "dynamics.md"), "w") as fh:
        fh.write(md)
