"""The notebooks run end to end on the small settings, carry no outputs, and their glue is right.

The notebooks execute with nbclient in a fresh kernel (the venv's python: jupyter
replaces the kernelspec's "python" with this interpreter), with the working
directory in a tmp dir, GPSJAX_NB_SMALL=1 and the same persistent compilation
cache as the rest of the suite (tests/conftest.py), so a warm cache makes them fast.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

import gpsjax  # noqa: F401  (float64)
from gpsjax import history
import notebook_utils as nbu
from gpsjax.config import RigConfig, check_compatible
from gpsjax.dynamics import LinearGaussianDynamics

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = REPO / "notebooks"
NAMES = ("01_rig.ipynb", "02_gps_walkthrough.ipynb", "03_results.ipynb")


# ----------------------------------------------------------------------------- glue


def _random_dynamics(rng, T, dx, du):
    A = rng.normal(size=(T, dx, dx))
    return LinearGaussianDynamics(
        F=jnp.asarray(rng.normal(size=(T, dx, dx + du))), f=jnp.asarray(rng.normal(size=(T, dx))),
        Sigma=jnp.asarray(A @ np.swapaxes(A, -1, -2) + np.eye(dx)),
        x0_mean=jnp.zeros(dx), x0_cov=jnp.eye(dx))


def test_one_step_prediction_matches_numpy_loop():
    rng = np.random.default_rng(0)
    T, dx, du, M = 5, 6, 2, 3
    dyn = _random_dynamics(rng, T, dx, du)
    X, U = rng.normal(size=(M, T + 1, dx)), rng.normal(size=(M, T, du))
    F, f, S = (np.asarray(a) for a in (dyn.F, dyn.f, dyn.Sigma))
    ref = np.empty((M, T, dx))
    for m in range(M):
        for t in range(T):
            ref[m, t] = F[t] @ np.concatenate([X[m, t], U[m, t]]) + f[t]
    pred = nbu.one_step_prediction(dyn, jnp.asarray(X), jnp.asarray(U))
    np.testing.assert_allclose(pred, ref, rtol=1e-12, atol=1e-12)
    jitted = jax.jit(nbu.one_step_prediction)(dyn, jnp.asarray(X), jnp.asarray(U))
    np.testing.assert_allclose(jitted, pred, rtol=1e-12, atol=1e-12)
    err, z = nbu.prediction_errors(dyn, jnp.asarray(X), jnp.asarray(U))
    np.testing.assert_allclose(err, X[:, 1:] - ref, rtol=1e-12, atol=1e-12)
    std = np.sqrt(np.stack([np.diag(S[t]) for t in range(T)]))
    np.testing.assert_allclose(z, (X[:, 1:] - ref) / std, rtol=1e-12, atol=1e-12)
    # one condition per model, vmapped over conditions (no rollout axis)
    dyn2 = jax.tree.map(lambda a: jnp.stack([a, 2 * a]), dyn)
    both = jax.vmap(nbu.one_step_prediction)(dyn2, jnp.asarray(X[:2]), jnp.asarray(U[:2]))
    np.testing.assert_allclose(both[0], ref[0], rtol=1e-12, atol=1e-12)
    ref1 = np.stack([2 * F[t] @ np.concatenate([X[1, t], U[1, t]]) + 2 * f[t] for t in range(T)])
    np.testing.assert_allclose(both[1], ref1, rtol=1e-12, atol=1e-12)


def test_one_step_prediction_refuses_wrong_shapes():
    dyn = _random_dynamics(np.random.default_rng(1), 4, 3, 1)
    with pytest.raises(ValueError, match="X: \\[..., 5, 3\\]"):
        nbu.one_step_prediction(dyn, jnp.zeros((4, 3)), jnp.zeros((4, 1)))
    with pytest.raises(ValueError, match="U"):
        nbu.one_step_prediction(dyn, jnp.zeros((5, 3)), jnp.zeros((4, 2)))


def test_rollouts_since_reads_the_ring_buffer():
    from types import SimpleNamespace

    from gpsjax.gps import insert_rollouts

    rng = np.random.default_rng(4)
    N, M, T, dx, du = 2, 5, 3, 4, 1
    X = jnp.asarray(rng.normal(size=(N, M, T + 1, dx)))
    U = jnp.asarray(rng.normal(size=(N, M, T, du)))
    valid, count = jnp.ones((N, M), bool), jnp.array([4, 9])  # the second wraps around
    X_new = jnp.asarray(rng.normal(size=(N, 3, T + 1, dx)))
    U_new = jnp.asarray(rng.normal(size=(N, 3, T, du)))
    bX, bU, _, c = insert_rollouts(X, U, valid, count, X_new, U_new)
    got_X, got_U = nbu.rollouts_since(SimpleNamespace(X=X, U=U, count=count),
                                      SimpleNamespace(X=bX, U=bU, count=c))
    np.testing.assert_array_equal(got_X, X_new)
    np.testing.assert_array_equal(got_U, U_new)
    with pytest.raises(ValueError, match="new rollouts"):
        nbu.rollouts_since(SimpleNamespace(X=X, U=U, count=count),
                           SimpleNamespace(X=bX, U=bU, count=count + jnp.array([1, 2])))


def test_scale_lag_recovers_a_known_shift():
    rng = np.random.default_rng(2)
    dt = 0.5
    t = np.arange(41) * dt
    start, rate = rng.uniform(2.0, 4.0), rng.uniform(20.0, 40.0)
    poured = np.clip((t - start) * rate, 0.0, 120.0)  # a ramp, then the pour stops
    lag = rng.uniform(0.3, 1.2)
    reading = np.interp(t - lag, t, poured) + rng.normal(0, 0.05, t.shape)
    est, shifts, mse = nbu.scale_lag(poured, reading, dt, resolution_s=0.01)
    assert abs(est - lag) <= 0.03
    assert mse.shape == shifts.shape and np.argmin(mse) == np.argmin(np.abs(shifts - est))
    with pytest.raises(ValueError, match="dt"):
        nbu.scale_lag(poured, reading, 0.0)
    with pytest.raises(ValueError, match="poured, reading"):
        nbu.scale_lag(poured, reading[:-1], dt)


def test_state_labels_follow_history_augment():
    n, T = 3, 6
    S = jnp.asarray(100.0 * np.arange(T + 1)[:, None] + np.arange(4)[None, :])  # S[t, d] = 100 t + d
    X = np.asarray(history.augment(S, n))
    labels = nbu.state_labels(n)
    assert len(labels) == X.shape[1] == 4 * n
    for k, lab in enumerate(labels):
        sym, lagged = lab.split("_t")
        j = int(lagged[1:]) if lagged else 0
        d = nbu.RIG_STATE_SYMBOLS.index(sym)
        assert X[T, k] == 100.0 * (T - j) + d  # column k is entry d of s_{t-j}
    with pytest.raises(ValueError, match="n=0"):
        nbu.state_labels(0)


def test_settings_from_the_environment(monkeypatch):
    monkeypatch.setenv(nbu.SMALL_ENV, "1")
    assert nbu.small_settings()
    rig, task, gps = nbu.gps_configs()
    check_compatible(rig, task)
    assert (task.horizon, task.num_conditions) == (10, 3) and gps.history == 2
    from gpsjax.experiment import validate

    validate(rig, task, gps)
    for off in ("", "0", "false"):
        monkeypatch.setenv(nbu.SMALL_ENV, off)
        assert not nbu.small_settings()
    _, task_full, gps_full = nbu.gps_configs()
    assert task_full.horizon == 50 and gps_full.inner_steps >= gps.inner_steps


def test_render_rig_reports_a_missing_backend():
    with pytest.raises(ValueError, match="angles"):
        nbu.render_rig(RigConfig(), [])
    frames, message = nbu.render_rig(RigConfig(), [0.0], backends=("no-such-gl",), timeout_s=60)
    assert frames is None and "no-such-gl" in message and "skipped" in message


# ----------------------------------------------------------------------------- notebooks


@pytest.mark.parametrize("name", NAMES)
def test_committed_notebooks_carry_no_outputs(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.outputs == [] and c.execution_count is None for c in code)
    assert any("import gpsjax" in c.source for c in code)
    assert nb.metadata.kernelspec.name == "python3"


def _execute(name: str, cwd: Path, append=(), **env) -> nbformat.NotebookNode:
    cache = jax.config.jax_compilation_cache_dir or str(REPO / ".jax_cache")
    env = {nbu.SMALL_ENV: "1", "JAX_COMPILATION_CACHE_DIR": cache,
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5", **env}
    # the kernel must be this interpreter (the venv with gpsjax)
    check = f"import sys; assert sys.executable == {sys.executable!r}, sys.executable"
    # and the collector tuned as in this process (conftest): 0.5-1.5 s less a kernel
    tune = "import gpsjax; gpsjax.tune_gc()"
    nb, _ = nbu.execute_notebook(NOTEBOOKS / name, cwd, env=env, prepend=[check, tune], append=append)
    return nb


def test_01_rig(tmp_path):
    nb = _execute("01_rig.ipynb", tmp_path)
    text = nbu.notebook_text(nb)
    assert "the reading lags the truth by about" in text
    rendered = "rendered with MUJOCO_GL=" in text
    assert rendered or "picture skipped" in text
    assert nbu.notebook_images(nb) == 3 + rendered  # V_cap/onset, outflow, the pour (+ the picture)
    assert not list(tmp_path.iterdir())  # wrote nothing


def test_02_gps_walkthrough(tmp_path):
    nb = _execute("02_gps_walkthrough.ipynb", tmp_path)
    assert nbu.notebook_images(nb) == 5  # data, dynamics, iLQG, policy fit, errors
    assert "errors (g):" in nbu.notebook_text(nb)
    assert not list(tmp_path.iterdir())


def _fake_results(rng, n: int, iterations: int = 5, N: int = 3) -> dict:
    """A results.json of gpsjax.experiment's schema, with made-up errors shrinking per iteration."""
    fills = np.linspace(200.0, 400.0, N)
    rows = []
    for i in range(1, iterations + 1):
        e = 60.0 * np.exp(-i / (1.0 + n)) * rng.normal(size=N)
        rows.append({"iteration": i, "errors_g": e.tolist(), "mean_abs_error_g": float(np.abs(e).mean()),
                     "max_abs_error_g": float(np.abs(e).max()), "std_error_g": float(e.std()),
                     "cost": float(rng.uniform(10, 100)), "wall_s": 0.1})
    ok = [r["iteration"] for r in rows if r["max_abs_error_g"] <= 10.0]
    gen_f = rng.uniform(200.0, 400.0, 4)
    gen_e = rng.normal(0, 5, 4)
    return {
        "config": {"rig": {}, "task": {"num_conditions": N, "horizon": 10, "history": n},
                   "gps": {"history": n}, "experiment": {"iterations": iterations, "seeds": 1}},
        "fills_g": fills.tolist(), "iterations": rows, "converged_iteration": ok[0] if ok else None,
        "timing": {"compile_s": 1.0, "run_s": 2.0}, "device": "cpu", "versions": {"gpsjax": "0"},
        "generalization": {"fills_g": gen_f.tolist(), "errors_g": gen_e.tolist(),
                           "mean_abs_error_g": float(np.abs(gen_e).mean()),
                           "max_abs_error_g": float(np.abs(gen_e).max())},
    }


def test_03_results(tmp_path):
    """With both ablation runs the notebook draws the ablation; then, in the same kernel (one
    kernel's start and imports, not two), its ablation cell again with the n = 1 run gone
    skips it and names the missing run."""
    rng = np.random.default_rng(3)
    paths = {}
    for key, n in (("main", 4), ("n1", 1), ("n4", 4)):
        paths[key] = tmp_path / key / "results.json"
        paths[key].parent.mkdir()
        paths[key].write_text(json.dumps(_fake_results(rng, n)))
    main = json.loads(paths["main"].read_text())
    code = [c.source for c in nbformat.read(NOTEBOOKS / "03_results.ipynb", as_version=4).cells
            if c.cell_type == "code"]
    ablation_cell, = [src for src in code if "history ablation skipped" in src]
    nb = _execute("03_results.ipynb", tmp_path, GPSJAX_RESULTS=str(paths["main"]),
                  GPSJAX_ABLATION_N1=str(paths["n1"]), GPSJAX_ABLATION_N4=str(paths["n4"]),
                  append=[f"Path({str(paths['n1'])!r}).unlink()", ablation_cell])
    again = nb.cells[-1]
    text = nbu.notebook_text(nb)
    assert f"converged (all conditions within 10 g) at iteration: {main['converged_iteration']}" in text
    for r in main["iterations"]:
        assert f"{r['iteration']:5d} {r['mean_abs_error_g']:8.2f} {r['max_abs_error_g']:8.2f}" in text
    assert text.count("history ablation skipped") == 1  # the appended cell's alone (below)
    # Figure 3 (a) and (b), generalization, the ablation; the cell run again draws nothing
    assert nbu.notebook_images(nb) == 4
    assert [o.get("text", "") for o in again.outputs] == [
        f"history ablation skipped: no results for n = 1 ({paths['n1']})\n"]
    assert "pour animation skipped" in text and "not a run directory" in text  # results.json alone
