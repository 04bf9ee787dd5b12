"""Scratch: profile by HLO op (kernel) name, and save the compiled HLO text, for the 1,024-seed
policy fit and the whole iteration."""
import collections, gzip, os, sys, tempfile, time
sys.path.insert(0, "experiments")
import gpsjax  # noqa
import jax, jax.numpy as jnp, numpy as np
import bench_profile as bpf, bench_gps, bench_policy as bp
from gpsjax.policy import PolicyFitConfig, fit_policy, init_opt_state, init_policy
OUT = os.environ.get("OUT", "/tmp")

def prof(name, compiled, args, top=60):
    txt = compiled.as_text()
    with gzip.open(f"{OUT}/{name}.hlo.txt.gz", "wt") as f:
        f.write(txt)
    where = bpf.source_lines(txt)
    jax.block_until_ready(compiled(*args))
    d = tempfile.mkdtemp()
    with jax.profiler.trace(d):
        jax.block_until_ready(compiled(*args))
    ev, _ = bpf.device_events(d)
    dur, n = collections.Counter(), collections.Counter()
    for e in ev:
        k = (e.get("args", {}).get("hlo_op") or e["name"]).lstrip("%")
        dur[k] += e.get("dur", 0); n[k] += 1
    tot = sum(dur.values())
    with open(f"{OUT}/{name}_ops.txt", "w") as f:
        print(f"{name}: {tot/1e3:.1f} ms kernel time, {len(ev)} kernels", file=f)
        for k, d_ in dur.most_common(200):
            print(f"{d_/1e3:9.2f} ms {n[k]:7d} {k:50s} {where.get(k, '?')}", file=f)
    print(open(f"{OUT}/{name}_ops.txt").read()[:6000], flush=True)

S = 1024
if "fit" in sys.argv[1:]:
    rng, X_hat, U_hat, K, prec, a, B = bp.make_problem()
    rep = lambda A: jnp.asarray(np.broadcast_to(A, (S,) + A.shape).copy())
    Xs, Us, Ks = rep(X_hat), rep(U_hat), rep(K)
    keys = jax.random.split(jax.random.key(2), S)
    cfg = PolicyFitConfig(step_dtype="float32", sample_dtype="float32")
    params = jax.vmap(lambda k: init_policy(k, X_hat, U_hat))(keys)
    opt = jax.vmap(lambda p: init_opt_state(p, cfg))(params)
    f = jax.jit(jax.vmap(lambda *a: fit_policy(*a, cfg), in_axes=(0, 0, 0, 0, 0, 0)))
    args = (params, opt, Xs, Us, Ks, keys)
    prof("fit", f.lower(*args).compile(), args)
if "it" in sys.argv[1:]:
    from gpsjax.experiment.configs import MANY_SEEDS
    rig_cfg, cfg = bench_gps.configs_of(list(MANY_SEEDS))
    g = bench_gps._gps(cfg, None, rig_cfg)
    states = jax.jit(jax.vmap(g.init))(jax.random.split(jax.random.PRNGKey(0), S))
    t0 = time.time(); c = jax.jit(jax.vmap(g.iteration)).lower(states).compile(); print("compile", time.time() - t0)
    prof("it", c, (states,), top=80)
