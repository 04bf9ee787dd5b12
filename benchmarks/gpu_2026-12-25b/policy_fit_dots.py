"""Scratch: the policy fit at K seeds (many-seed dtypes), Dense's dot against multiply-sum."""
import functools, sys, time, types, json
sys.path.insert(0, "experiments")
import gpsjax  # noqa
import jax, jax.numpy as jnp, numpy as np
import flax.linen as linen
import gpsjax.policy.network as netmod
from gpsjax.policy import PolicyFitConfig, fit_policy, init_opt_state, init_policy
import bench_policy as bp

def mulsum(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
    return jnp.sum(lhs[..., :, None] * rhs, axis=-2)

def dense_with(which):
    def D(*a, name=None, **k):
        if which == "all" or (which == "out" and name == "out") or (which == "hidden" and name == "hidden"):
            k["dot_general"] = mulsum
        if which == "highest":
            k["precision"] = jax.lax.Precision.HIGHEST
        return linen.Dense(*a, name=name, **k)
    return D

S = int(sys.argv[1]) if len(sys.argv) > 1 else 1024
variants = sys.argv[2].split(",") if len(sys.argv) > 2 else ["dot", "all", "out", "hidden", "highest"]
rng, X_hat, U_hat, K, prec, a, B = bp.make_problem()
rep = lambda A: jnp.asarray(np.broadcast_to(A, (S,) + A.shape).copy())
Xs, Us, Ks = rep(X_hat), rep(U_hat), rep(K)
keys = jax.random.split(jax.random.key(2), S)
res = {}
for steps in (200, 1):
    cfg = PolicyFitConfig(step_dtype="float32", sample_dtype="float32", num_steps=steps)
    for v in variants:
        ns = types.SimpleNamespace(**{k: getattr(linen, k) for k in dir(linen) if not k.startswith("__")})
        ns.Dense = dense_with(v) if v != "dot" else linen.Dense
        netmod.nn = ns
        params = jax.vmap(lambda k: init_policy(k, X_hat, U_hat))(keys)
        opt = jax.vmap(lambda p: init_opt_state(p, cfg))(params)
        f = jax.jit(jax.vmap(fit_policy, in_axes=(0, 0, 0, 0, 0, 0, None)), static_argnums=6)
        t0 = time.perf_counter(); out = jax.block_until_ready(f(params, opt, Xs, Us, Ks, keys, cfg)); c = time.perf_counter() - t0
        ts = []
        for _ in range(5):
            t0 = time.perf_counter(); jax.block_until_ready(f(params, opt, Xs, Us, Ks, keys, cfg)); ts.append(time.perf_counter() - t0)
        loss = float(jnp.mean(out[2]["final_loss"]))
        r = dict(variant=v, steps=steps, seeds=S, first_s=round(c, 3), run_ms=round(1e3 * float(np.median(ts)), 3), final_loss=loss)
        print(r, flush=True); res[f"{v}_{steps}"] = r
netmod.nn = linen
