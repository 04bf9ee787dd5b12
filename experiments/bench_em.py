"""Benchmark of EM's two heavy products at the size of a many-seed GPS iteration's prior fits.

A 1,024-seed iteration fits 10,240 mixtures (seeds x conditions), each over the buffer's
30 x 50 = 1,500 transition points of D = 21 (dx = 16, du = 1, the newest block of 4), K = 8.
For that many lanes (vmapped, float64), compile time apart from run time:

- the E-step's log-densities, gpsjax.dynamics.component_log_probs in its two forms
  (stacked: one matmul for all components; per component);
- the M-step's second moments sum_n r_nk z_n z_n^T in several forms (the two of
  gpsjax.dynamics.second_moments, which _m_step uses: the einsum on the CPU, the stacked rows
  elsewhere; and others that XLA lays out differently);
- the whole warm-started fit (fit_gmm from a mixture, 10 iterations) with each E-step form.

Each row's max_rel_diff is its largest difference from the first form of its group,
relative to max(1, |value|).

    python experiments/bench_em.py [--lanes 10240]

writes benchmarks/dynamics_em[_gpu].json and .md (under "Dynamics fit" in BENCHMARKS.md).
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

import gpsjax  # noqa: F401  (float64)
from gpsjax.dynamics import GMM, component_log_probs, fit_gmm, second_moments
from gpsjax.dynamics import gaussian as gaussian_module

from bench_common import timed, write

N, D, K = 1500, 21, 8


def moments_stacked_right(r, z):
    """z transposed times the [N, K D] weighted rows."""
    return jnp.swapaxes((z.T @ (r[:, :, None] * z[:, None, :]).reshape(N, K * D)).reshape(D, K, D), 0, 1)


def moments_per_component(r, z):
    """One [D, N] @ [N, D] product per component, in a loop."""
    return jax.lax.map(lambda rk: (rk[:, None] * z).T @ z, r.T)


def data(lanes: int):
    k = jax.random.split(jax.random.PRNGKey(0), 4)
    z = jax.random.normal(k[0], (lanes, N, D))
    means = jax.random.normal(k[1], (lanes, K, D))
    B = jax.random.normal(k[2], (lanes, K, D, D)) / jnp.sqrt(D)
    covs = B @ jnp.swapaxes(B, -1, -2) + 1e-3 * jnp.eye(D)
    r = jax.nn.softmax(jax.random.normal(k[3], (lanes, N, K)), -1)
    return z, means, covs, r


def row(group, form, lanes, fn, args, ref=None):
    out, compile_s, run_s = timed(jax.jit(fn), *args)
    diff = 0.0
    if ref is not None:
        diff = max(float(jnp.max(jnp.abs(a - b) / jnp.maximum(1.0, jnp.abs(b))))
                   for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(ref)))
    r = {"group": group, "form": form, "lanes": lanes, "compile_s": round(compile_s, 3),
         "run_ms": round(1e3 * run_s, 3), "max_rel_diff": diff}
    print(r, flush=True)
    return out, r


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--lanes", type=int, default=None, help="default: 10240 on a GPU, 64 on a CPU")
    a = p.parse_args()
    backend = jax.default_backend()
    lanes = a.lanes or (64 if backend == "cpu" else 10240)
    z, means, covs, r = data(lanes)
    rows = []
    ref = None
    for form, stacked in (("per component", False), ("stacked", True)):
        fn = jax.vmap(lambda x, m, c, s=stacked: component_log_probs(x, m, c, stacked=s))
        out, rw = row("E-step log N [N, K]", form, lanes, fn, (z, means, covs), ref)
        ref = out if ref is None else ref
        rows.append(rw)
    del ref, out
    ref = None
    einsum = lambda r, z: second_moments(r, z, stacked=False)  # (the CPU's)
    stacked_left = lambda r, z: second_moments(r, z, stacked=True)  # the [N, K D] rows' GEMM (the GPU's)
    for form, fn in (("einsum (_m_step)", einsum), ("stacked rows, left", stacked_left),
                     ("stacked rows, right", moments_stacked_right), ("per component", moments_per_component)):
        out, rw = row("M-step moments [K, D, D]", form, lanes, jax.vmap(fn), (r, z), ref)
        ref = out if ref is None else ref
        rows.append(rw)
    del ref, out
    init = GMM(weights=jnp.full((lanes, K), 1.0 / K), means=means, covs=covs)
    keys = jax.random.split(jax.random.PRNGKey(1), lanes)
    ref = None
    for form, stacked in (("per component", False), ("stacked", True)):
        gaussian_module._stacked_default = lambda s=stacked: s
        fit = jax.vmap(lambda x, k, i: fit_gmm(x, k, K, 10, 1e-6, init=i, tol=1e-3)[0])
        out, rw = row("fit_gmm warm, 10 iterations", form, lanes, fit, (z, keys, init), ref)
        ref = out if ref is None else ref
        rows.append(rw)
    md = write("dynamics_em" if backend == "cpu" else "dynamics_em_gpu", rows,
               ["group", "form", "lanes", "compile_s", "run_ms", "max_rel_diff"],
               f"EM's products at {lanes} lanes x {N} points, D = {D}, K = {K} (float64)")
    print(md)


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
