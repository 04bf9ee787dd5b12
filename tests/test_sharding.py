"""Seeds sharded over devices give the unsharded vmapped results (gpsjax.sharding).

The multi-device checks run in a subprocess (this file run as a script) with
XLA_FLAGS=--xla_force_host_platform_device_count=4, which must be set before
jax is imported; this process has one CPU device and checks the validation.

The iteration sharded in chunks (each device's seeds one at a time) is a stand-in of a few
lines with the patterns that matter (a state carried over iterations, a key-dependent while
loop, metrics): sharded_iteration does not see what the iteration computes, and the GPS
iteration's own sharded check is the experiment runner's. That one runs the MJX rig on the
tiny configuration of test_experiment: 2 seeds on 2 of the child's devices against the same
run on this process's one device, which is test_experiment's two_seeds run (the same programs:
the suite compiles them once). (Until 2026-12-25 the chunked check ran the GPS iteration on
tests/toy_rig.py's stand-in rig: 25 of the child's 51 s, its three programs compiled for it
alone.) Each
device runs the one-device program of its one seed, which this process keeps in the store
(test_experiment's `full` run's programs), so the child traces no GPS program and compiles
only its own. experiments/bench_sharding.py times the real rig sharded.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

import gpsjax  # noqa: F401  (float64)
from gpsjax import sharding as sh
from conftest import xla_flags_with_devices

REPO = Path(__file__).resolve().parent.parent
NUM_DEVICES, NUM_SEEDS, ITERS = 4, 8, 2
# The experiment runner's check: 2 seeds (test_experiment's two_seeds run, whose programs the
# parent reuses) on 2 of the child's devices.
# (4 fills: the one-seed evaluation program of test_experiment's runs, E = 4, is each device's)
EXP_SEEDS, EXP_DEVICES, EVAL_FILLS = 2, 2, [220.0, 250.0, 300.0, 350.0]
EXP_RUN = dict(seeds=EXP_SEEDS, seed=0, eval_fills=0, progress=False, figures=False)  # as two_seeds


# ---- the stand-in per-seed functions ----------------------------------------------------

def cheap(key):
    """A per-seed function with the patterns that matter: a key-dependent while loop, and the
    lax.cond of MJX's solver, whose one branch returns a constant (invariant across devices)."""
    k_n, k_x = jax.random.split(key)
    n = jax.random.randint(k_n, (), 1, 20)
    i, x = lax.while_loop(lambda c: c[0] < n, lambda c: (c[0] + 1, 0.5 * c[1] + jnp.sin(c[1])),
                          (0, jax.random.normal(k_x, (3,))))
    y, flag = lax.cond(x[0] > 0, lambda v: (v + 1.0, v[1] > 0), lambda v: (v, False), x)
    return {"x": y, "n": i, "flag": flag, "key": k_x}


def cheap_iteration(state):
    """One seed's stand-in iteration: state {"key", "x": [3], "iteration"} -> (state, metrics),
    each iteration's while loop as long as its key says, the state carried to the next."""
    key, k = jax.random.split(state["key"])
    out = cheap(k)
    x = 0.9 * state["x"] + out["x"]
    metrics = {"errors_g": jnp.sum(x) * 10.0, "n": out["n"], "flag": out["flag"]}
    return {"key": key, "x": x, "iteration": state["iteration"] + 1}, metrics


# ---- comparisons ----------------------------------------------------------------------

def worst_differences(ref, got) -> dict:
    """{leaf path: max|got - ref| / max(1, max|ref|)} for float leaves, exact 0/1 for the others."""
    out = {}
    for (path, r), g in zip(jax.tree_util.tree_leaves_with_path(ref), jax.tree.leaves(got)):
        r, g = np.asarray(r), np.asarray(g)
        if r.shape != g.shape:
            out[jax.tree_util.keystr(path)] = float("inf")
        elif np.issubdtype(r.dtype, np.floating):
            out[jax.tree_util.keystr(path)] = float(np.max(np.abs(g - r)) / max(1.0, np.max(np.abs(r))))
        else:
            out[jax.tree_util.keystr(path)] = float(not np.array_equal(r, g))
    return out


def layouts(tree) -> dict:
    """{leaf path: (devices it spans, its spec, rows of each addressable shard)}."""
    out = {}
    for path, x in jax.tree_util.tree_leaves_with_path(tree):
        rows = sorted({s.data.shape[0] if s.data.ndim else 0 for s in x.addressable_shards})
        out[jax.tree_util.keystr(path)] = (len(x.sharding.device_set), str(x.sharding.spec), rows)
    return out


def child(resume_dir: Path) -> dict:
    """The checks on 4 devices; returns what the parent asserts on."""
    report = {"devices": len(jax.devices())}
    mesh = sh.seed_mesh()
    keys = jax.random.split(jax.random.PRNGKey(0), NUM_SEEDS)

    ref = jax.vmap(cheap)(keys)
    for method in sh.METHODS:
        got = sh.sharded_init(cheap, mesh, method=method)(keys)
        report[f"cheap_{method}"] = {"diff": worst_differences(ref, got), "layout": layouts(got)}
    expected = jax.device_get((jax.vmap(cheap)(ref["key"]), ref["n"]))
    placed = sh.shard_states(ref, mesh)
    donated = sh.sharded_iteration(lambda s: (cheap(s["key"]), s["n"]), mesh, donate=True)(placed)
    report["donated"] = worst_differences(expected, donated)

    states = {"batched": np.arange(NUM_SEEDS * 3.0).reshape(NUM_SEEDS, 3), "scalar": np.float64(2.5)}
    placed = sh.shard_states(states, mesh)
    report["shard_states"] = {"layout": layouts(placed),
                              "gathered": worst_differences(states, sh.gather(placed))}

    try:
        sh.sharded_init(cheap, mesh)(keys[:6])
        report["six_seeds"] = None
    except ValueError as e:
        report["six_seeds"] = str(e)

    # an iteration sharded in chunks (each device's 2 seeds one at a time, over_seeds'
    # lax.map inside shard_map); the unchunked sharded GPS iteration is the experiment
    # runner's, checked on the MJX rig below
    state0 = {"key": keys, "x": jax.random.normal(jax.random.PRNGKey(3), (NUM_SEEDS, 3)),
              "iteration": jnp.zeros(NUM_SEEDS, jnp.int32)}
    step = jax.jit(jax.vmap(cheap_iteration))
    sharded_step = sh.sharded_iteration(cheap_iteration, mesh, chunk=1)
    ref_s, got_s = state0, sh.shard_states(state0, mesh)
    ref_m, got_m = [], []
    for _ in range(ITERS):
        ref_s, m = step(ref_s)
        ref_m.append(m)
        got_s, m = sharded_step(got_s)
        got_m.append(m)
    report["chunked"] = {
        "diff": worst_differences((ref_s, ref_m), (got_s, got_m)),
        "layout": layouts((got_s, got_m)),
        # the same comparison against other devices' seeds: what a mix-up would look like
        "rolled": worst_differences(jax.tree.map(lambda x: np.roll(np.asarray(x), 2, axis=0), ref_m),
                                    got_m),
        "errors_g_ref": np.asarray(ref_m[-1]["errors_g"]).tolist(),
    }
    report["experiment"] = experiment_child(resume_dir)
    return report


def experiment_child(resume_dir: Path) -> dict:
    """The experiment runner on the MJX rig (the test_experiment tiny config): 2 seeds split
    over 2 devices, the run checkpointed on one device by the parent (resume_dir) resumed on
    2, and the evaluation; the parent compares them with its one-device run."""
    import tempfile

    from gpsjax import experiment as ex
    from gpsjax.experiment import stored
    from test_experiment import GPS, RIG, TASK

    traced = []  # the programs this process traces (none: each device's is in the store)
    export_flat = stored.export_flat
    stored.export_flat = lambda fn, *args: traced.append(str(jax.tree.leaves(args)[0].shape)) or export_flat(fn, *args)
    out = Path(tempfile.mkdtemp())
    runs = {"split": ex.run_experiment(RIG, TASK, GPS, out=out / "split", iterations=2,
                                       devices=EXP_DEVICES, **EXP_RUN),
            "resumed": ex.run_experiment(RIG, TASK, GPS, out=resume_dir, iterations=2,
                                         devices=EXP_DEVICES, resume=True, **EXP_RUN)}
    state, state1, metrics, errors = first_iteration_evaluated(EXP_DEVICES)
    try:
        ex.run_experiment(RIG, TASK, GPS, out=out / "bad", iterations=1, devices=3, **EXP_RUN)
        bad = None
    except ValueError as e:
        bad = str(e)
    return {
        "devices_used": {k: r["devices_used"] for k, r in runs.items()},
        "errors_g": {k: ex.errors_array(r).tolist() for k, r in runs.items()},
        "resumed_rows": runs["resumed"]["iterations"],
        "evaluation": np.asarray(sh.gather(errors)).tolist(),
        "state_layout": layouts((state, state1, metrics, errors)),
        "three_devices": bad, "bad_dir_exists": (out / "bad").exists(), "traced": traced,
    }


def first_iteration_evaluated(devices: int):
    """The runner's programs for EXP_SEEDS seeds on `devices` devices: (init state, state and
    metrics after one iteration, that policy's errors on EVAL_FILLS [EXP_SEEDS, E]). On one
    device the errors are the one-seed evaluation program's, seed by seed (the program each
    device of the split run calls; no 2-seed evaluation compiled for the reference)."""
    from gpsjax import experiment as ex
    from test_experiment import GPS, RIG, TASK

    progs = ex.build_programs(RIG, TASK, GPS, EXP_SEEDS, devices)
    keys = progs.place(ex.seed_keys(0, EXP_SEEDS))
    state = progs.init(keys)
    state1, metrics = progs.iteration(state)
    fills = jnp.asarray(EVAL_FILLS)
    if devices > 1:
        return state, state1, metrics, progs.evaluate(len(EVAL_FILLS))[0](state1.params, fills, keys)
    evaluate, _ = ex.build_programs(RIG, TASK, GPS, 1).evaluate(len(EVAL_FILLS))
    seed = lambda tree, s: jax.tree.map(lambda a: a[s:s + 1], tree)
    errors = [evaluate(seed(state1.params, s), fills, seed(keys, s)) for s in range(EXP_SEEDS)]
    return state, state1, metrics, jnp.concatenate(errors)


def one_device_runs(out: Path) -> dict:
    """This process's one device: test_experiment's two_seeds run (the same programs, so the
    suite compiles them once), a 1-iteration run checkpointed into out / "resumed" for the
    child to resume, and the evaluation of the first iteration's policy on EVAL_FILLS."""
    from gpsjax import experiment as ex
    from test_experiment import GPS, RIG, TASK

    ex.build_programs(RIG, TASK, GPS, 1).evaluate(len(EVAL_FILLS))  # each device's, in the store
    full = ex.run_experiment(RIG, TASK, GPS, out=out / "one", iterations=2, **EXP_RUN)
    first = ex.run_experiment(RIG, TASK, GPS, out=out / "resumed", iterations=1, **EXP_RUN)
    errors = first_iteration_evaluated(1)[-1]
    return {"errors_g": ex.errors_array(full), "first_row": first["iterations"][0],
            "evaluation": np.asarray(errors), "resume_dir": out / "resumed"}


@pytest.fixture(scope="module")
def one_device(tmp_path_factory):
    return one_device_runs(tmp_path_factory.mktemp("one_device"))


@pytest.fixture(scope="module")
def report(one_device):
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=xla_flags_with_devices(NUM_DEVICES),
               JAX_COMPILATION_CACHE_DIR=str(REPO / ".jax_cache"), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.5",
               PYTHONPATH=os.pathsep.join([str(REPO), str(REPO / "notebooks"), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), str(one_device["resume_dir"])],
                          env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-5000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ---- on 4 devices -----------------------------------------------------------------------

def _assert_seed_layout(layout: dict):
    assert layout
    for path, (ndev, spec, rows) in layout.items():
        assert ndev == NUM_DEVICES, path
        assert spec == str(sh.P(sh.SEEDS)), (path, spec)
        assert rows == [NUM_SEEDS // NUM_DEVICES], (path, rows)


def test_child_sees_four_devices(report):
    assert report["devices"] == NUM_DEVICES


@pytest.mark.parametrize("method", sh.METHODS)
def test_cheap_function_sharded_matches_vmap(report, method):
    r = report[f"cheap_{method}"]
    assert r["diff"] and max(r["diff"].values()) <= 1e-12, r["diff"]
    _assert_seed_layout(r["layout"])


def test_donated_iteration_matches(report):
    assert max(report["donated"].values()) <= 1e-12, report["donated"]


def test_shard_states_splits_batched_and_replicates_scalars(report):
    r = report["shard_states"]
    assert r["layout"]["['batched']"] == [NUM_DEVICES, str(sh.P(sh.SEEDS)), [NUM_SEEDS // NUM_DEVICES]]
    assert r["layout"]["['scalar']"][:2] == [NUM_DEVICES, str(sh.P())]
    assert max(r["gathered"].values()) == 0.0


def test_indivisible_seed_count_names_both(report):
    msg = report["six_seeds"]
    assert msg is not None and "num_seeds=6" in msg and "4 devices" in msg


def test_iteration_in_chunks_sharded_matches_unsharded(report):
    """In chunks, each device's 2 seeds one at a time: two iterations' states and metrics as
    the vmapped run's, and a mix-up of seeds would show."""
    r = report["chunked"]
    diff = r["diff"]
    assert any("errors_g" in p for p in diff) and any("['x']" in p for p in diff) and len(diff) == 3 + 2 * 3  # the state, each iteration's metrics
    bad = {p: d for p, d in diff.items() if not d <= 1e-12}
    assert not bad, bad
    # the tolerance separates seeds: the reference's seeds shifted by one device fail it
    assert max(r["rolled"].values()) > 1e-3
    assert np.all(np.isfinite(r["errors_g_ref"]))


def test_iteration_in_chunks_outputs_sharded_over_four_devices(report):
    _assert_seed_layout(report["chunked"]["layout"])


def test_experiment_seeds_split_over_devices_match_one_device(report, one_device):
    r = report["experiment"]
    assert r["devices_used"] == {"split": EXP_DEVICES, "resumed": EXP_DEVICES}
    one = one_device["errors_g"]
    split, resumed = (np.asarray(r["errors_g"][k]) for k in ("split", "resumed"))
    assert one.shape == (2, EXP_SEEDS, 3) and np.all(np.isfinite(one))
    # grams; the seeds differ by O(10 g), rounding by far less
    np.testing.assert_allclose(split, one, rtol=0, atol=1e-6)
    np.testing.assert_allclose(resumed, one, rtol=0, atol=1e-6)
    assert np.max(np.abs(np.roll(one, 1, axis=1) - one)) > 1e-3
    np.testing.assert_allclose(r["evaluation"], one_device["evaluation"], rtol=0, atol=1e-6)
    assert np.ptp(one_device["evaluation"]) > 1e-3
    # the resumed run's first row is the one checkpointed on one device, not recomputed
    assert r["resumed_rows"][0] == one_device["first_row"]
    layout = r["state_layout"]  # init, iteration (state and metrics) and evaluation outputs
    assert any(p.startswith("[3]") for p in layout) and any("errors_g" in p for p in layout)
    for path, (ndev, spec, rows) in layout.items():
        assert (ndev, spec, rows) == (EXP_DEVICES, str(sh.P(sh.SEEDS)), [1]), path


def test_experiment_over_devices_runs_the_stored_one_device_programs(report):
    """Each device runs the one-device program of its seeds, which this process stored: the
    child traced none (init, iteration, evaluation), it only compiled the mesh's program."""
    assert report["experiment"]["traced"] == []


def test_experiment_devices_must_divide_seeds(report):
    msg = report["experiment"]["three_devices"]
    assert msg is not None and "devices=3" in msg and f"seeds={EXP_SEEDS}" in msg
    assert not report["experiment"]["bad_dir_exists"]


# ---- on this process's one device: validation and the single-device path ---------------

def test_seed_mesh_default_spans_all_devices():
    mesh = sh.seed_mesh()
    assert mesh.axis_names == (sh.SEEDS,)
    assert mesh.size == len(jax.devices())


def test_one_device_sharded_equals_vmap():
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    mesh = sh.seed_mesh(jax.devices()[:1])
    got = sh.sharded_init(cheap, mesh)(keys)
    with jax.disable_jit():
        ref = jax.vmap(cheap)(keys)
    assert max(worst_differences(ref, got).values()) <= 1e-12


def test_over_seeds_in_chunks_equals_vmap():
    keys = jax.random.split(jax.random.PRNGKey(5), 6)
    ref = jax.vmap(cheap)(keys)
    for chunk in (None, 1, 2, 3, 6):
        got = jax.jit(sh.over_seeds(cheap, chunk))(keys)
        assert max(worst_differences(ref, got).values()) <= 1e-12, chunk
        # and it does chunk: a loop over chunks, none for all seeds at once
        assert ("scan" in str(jax.make_jaxpr(sh.over_seeds(cheap, chunk))(keys))) == (chunk not in (None, 6))
    with pytest.raises(ValueError, match="chunk=4: must divide the 6 seeds"):
        sh.over_seeds(cheap, 4)(keys)
    for bad in (0, 2.0, True):
        with pytest.raises(ValueError, match=f"chunk={bad!r}"):
            sh.over_seeds(cheap, bad)
    with pytest.raises(ValueError, match="only with method='shard_map'"):
        sh.sharded_iteration(cheap, sh.seed_mesh(jax.devices()[:1]), method="jit", chunk=2)


def test_chunked_evaluation_equals_vmap():
    from gpsjax.experiment import programs

    def evaluate(p, fills, key):  # one seed's errors on the fills: [E]
        return p["w"] @ p["w"] * fills + jax.random.normal(key, fills.shape)

    params = {"w": jax.random.normal(jax.random.PRNGKey(1), (4, 3))}
    fills, keys = jnp.linspace(1.0, 2.0, 5), jax.random.split(jax.random.PRNGKey(2), 4)
    ref = programs._evaluation(evaluate, None)(params, fills, keys)
    assert ref.shape == (4, 5)
    for chunk in (1, 2):
        got = jax.jit(programs._evaluation(evaluate, chunk))(params, fills, keys)
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=0)


def test_seed_chunk_normalizes_and_names_bad_values():
    from gpsjax.experiment import programs

    assert programs.seed_chunk(8, 2, None) is None and programs.seed_chunk(8, 2, 4) is None
    assert programs.seed_chunk(8, 2, 2) == 2 and programs.seed_chunk(8, 1, 2) == 2
    with pytest.raises(ValueError, match=r"seed_chunk=3: must divide the 4 seeds of each device \(seeds=8 over 2"):
        programs.seed_chunk(8, 2, 3)
    with pytest.raises(ValueError, match="seed_chunk=0"):
        programs.seed_chunk(8, 1, 0)
    assert programs._store_key(1, 2, 3, 8, "init") == (1, 2, 3, 8, "init")  # unchunked keys as before
    assert programs._store_key(1, 2, 3, 8, "init", 2) == (1, 2, 3, 8, "init", ("chunk", 2))


def test_bad_arguments_raise():
    dev = jax.devices()[0]
    mesh = sh.seed_mesh([dev])
    with pytest.raises(ValueError, match="at least one device"):
        sh.seed_mesh([])
    with pytest.raises(ValueError, match="listed twice"):
        sh.seed_mesh([dev, dev])
    with pytest.raises(ValueError, match="method='pmap'"):
        sh.sharded_iteration(cheap, mesh, method="pmap")
    with pytest.raises(ValueError, match="mesh="):
        sh.sharded_iteration(cheap, "mesh")
    with pytest.raises(ValueError, match="mesh="):
        sh.shard_states({"a": jnp.zeros(2)}, jax.sharding.Mesh(np.array([dev]), ("batch",)))
    with pytest.raises(ValueError, match=r"leading axes \[3, 4\]"):
        sh.shard_states({"a": jnp.zeros(4), "b": jnp.zeros((3, 2))}, mesh)


def test_seed_devices_defaults_and_names_bad_values():
    from gpsjax import experiment as ex

    assert ex.seed_devices(3) == 1 and ex.seed_devices(8, 1) == 1  # this process: one device
    with pytest.raises(ValueError, match="devices=2: JAX sees only 1"):
        ex.seed_devices(4, 2)
    with pytest.raises(ValueError, match="devices=0"):
        ex.seed_devices(4, 0)


def test_initialize_distributed_validates_and_skips_one_process():
    assert sh.initialize_distributed(None, 1, 0) is None
    assert not jax.distributed.is_initialized()
    with pytest.raises(ValueError, match="num_processes=0"):
        sh.initialize_distributed("host:1234", 0, 0)
    with pytest.raises(ValueError, match="process_id=2"):
        sh.initialize_distributed("host:1234", 2, 2)
    with pytest.raises(ValueError, match="coordinator_address='host'"):
        sh.initialize_distributed("host", 2, 0)


if __name__ == "__main__":
    print(json.dumps(child(Path(sys.argv[1]))))
