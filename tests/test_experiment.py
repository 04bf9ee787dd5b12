"""The experiment runner: one jitted iteration, resume, seeds, results.json, CLI validation, figures.

Every GPS run here uses ONE tiny configuration (T = 10, 3 conditions, n = 2, 2 inner
steps, short fits), so the whole file compiles exactly five programs: init and
iteration for K = 1 and K = 2 seeds, and the K = 1 evaluation (build_programs caches
them by config; the CLI runs hit the same cache). The runs are module fixtures that
several tests read.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import shutil
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from typer.testing import CliRunner

from gpsjax import experiment as ex
import notebook_utils as nbu
from gpsjax import plots
from gpsjax.config import TaskConfig
from gpsjax.control.cost import total_cost
from gpsjax.tasks.cost import make_pouring_cost
from gpsjax.tasks.pouring import overrides_of
from gpsjax import gps
from gpsjax.gps import GPSConfig

# The notebooks' small configuration (notebook_utils.gps_configs), so they share programs.
RIG, TASK, GPS = nbu.gps_configs(small=True)
# The same configuration on the command line (its --set strings, from the one definition).
TINY_ARGS = [a for item in overrides_of(TASK, TaskConfig(), "task") + overrides_of(GPS, GPSConfig(), "gps")
             for a in ("--set", item)] + ["--no-progress"]
EVAL = 4
runner = CliRunner()


def run(out, **kw):
    kw = {"iterations": 3, "seed": 0, "seeds": 1, "eval_fills": EVAL, "progress": False,
          "figures": False, **kw}
    return ex.run_experiment(RIG, TASK, GPS, out=out, **kw)


def cli(*args):
    return runner.invoke(ex.app, [*TINY_ARGS, *map(str, args)])


@pytest.fixture(scope="module")
def tmp(tmp_path_factory):
    return tmp_path_factory.mktemp("exp")


@pytest.fixture(scope="module")
def full(tmp):
    """3 uninterrupted iterations, seed 0, with figures."""
    return run(tmp / "full", figures=True)


@pytest.fixture(scope="module")
def resumed(tmp, full):
    """2 iterations through the CLI, then --resume to 3."""
    out = tmp / "resumed"
    r1 = cli("--iterations", 2, "--eval-fills", EVAL, "--no-figures", "--out", out)
    assert r1.exit_code == 0, r1.output
    first = json.loads((out / "results.json").read_text())
    r2 = cli("--iterations", 3, "--eval-fills", EVAL, "--no-figures", "--out", out, "--resume")
    assert r2.exit_code == 0, r2.output
    return first, json.loads((out / "results.json").read_text()), out


@pytest.fixture(scope="module")
def seed1(tmp, full):
    return run(tmp / "seed1", seed=1, iterations=2, eval_fills=0)


@pytest.fixture(scope="module")
def two_seeds(tmp, full):
    return run(tmp / "two", seed=0, seeds=2, iterations=2, eval_fills=0)


# ----------------------------------------------------------------------------- one iteration


def test_one_iteration_jitted_finite_and_lowers_the_cost():
    progs = ex.build_programs(RIG, TASK, GPS, 1)
    assert ex.build_programs(RIG, TASK, GPS, 1) is progs  # cached by config
    state0 = progs.init(ex.seed_keys(3, 1))
    state1, m = progs.iteration(state0)
    m = jax.device_get(m)
    N = TASK.num_conditions
    for k in ("errors_g", "ilqg_cost_before", "ilqg_cost_after", "ilqg_status"):
        assert np.shape(m[k]) == (1, N), k
    for k, v in m.items():
        if k != "eval_errors_g":
            assert np.all(np.isfinite(v)), k
    # the held policy's eval errors: measured once a policy is kept, NaN (not measured:
    # the initial clone is never evaluated) while none is
    assert np.all(np.isfinite(m["eval_errors_g"])) == bool(m["accepted"][0])
    assert np.all(np.isnan(m["eval_errors_g"])) != bool(m["accepted"][0])
    assert int(state1.iteration[0]) == 1
    # the kept policy's evaluation rollout and its noisy samples (sample_held)
    assert np.all(np.asarray(state1.count) == np.asarray(state0.count) + 1 + GPS.samples_per_iteration)
    if not m["accepted"][0]:  # a rejected step leaves the policy as it was
        chex_equal = jax.tree.map(lambda a, b: np.array_equal(a, b), state1.params, state0.params)
        assert all(jax.tree.leaves(chex_equal))
    # iLQG lowers the cost under the learned model: the last inner step's result is
    # cheaper than the nominal of the first, on every condition ...
    assert np.all(m["ilqg_cost_after"] < m["ilqg_cost_before"]), m
    # ... and so is the plain pouring cost of the planned trajectory against the PID
    # rollout it started from, computed here apart from the algorithm
    cost = make_pouring_cost(TASK.cost, TASK.horizon)
    c = lambda tr: np.asarray(jax.vmap(jax.vmap(lambda X, U: total_cost(cost, X, U)))(tr.X, tr.U))
    assert np.all(c(state1.trajectory) < c(state0.nominal))
    # the reported errors are the evaluation rollouts', error = poured - target in [-target, fill - target]
    assert np.all(m["errors_g"] >= -TASK.target_g - 1e-9)
    assert np.all(m["errors_g"] <= TASK.fills - TASK.target_g + 1e-9)


def test_reject_worse_keeps_the_cheaper_policy(full, two_seeds):
    """Accepted steps never raise the cost over the old policy's (same rig keys); a
    rejected step reports the old policy's cost."""
    rows = full["iterations"] + two_seeds["iterations"]
    seen = set()
    for row in rows:
        d = row["diagnostics"]
        if d["accepted"] == 1.0:
            assert row["cost"] <= d["cost_old"] * (1 + 1e-12), row
        elif d["accepted"] == 0.0:
            assert row["cost"] == pytest.approx(d["cost_old"], rel=1e-12), row
        seen.add(d["accepted"])
    assert seen, rows


def test_newest_rollouts_and_training_points_against_loops():
    """gps.newest_rollouts and gps.controller_training_points against plain loops."""
    from gpsjax.control.controller import LinearGaussianController, Trajectory
    rng = np.random.default_rng()
    N, M, T, dx, du, R, vmax = 3, 7, 5, 4, 1, 3, 1.0
    X = rng.normal(size=(N, M, T + 1, dx))
    count = rng.integers(R, 3 * M, size=N)
    got = np.asarray(gps.newest_rollouts(jnp.asarray(X), jnp.asarray(count), R))
    for i in range(N):
        for r in range(R):
            np.testing.assert_array_equal(got[i, r], X[i, (count[i] - 1 - r) % M])
    traj = Trajectory(X=jnp.asarray(rng.normal(size=(N, T + 1, dx))), U=jnp.asarray(rng.normal(size=(N, T, du))))
    K = rng.normal(size=(N, T, du, dx))
    P = rng.normal(size=(N, T, du, du))
    ctrl = LinearGaussianController(K=jnp.asarray(K), k=traj.U, cov=jnp.asarray(P), chol_cov=jnp.asarray(P),
                                    inv_cov=jnp.asarray(P))
    Xv = rng.normal(size=(N, R, T, dx))
    Xc, Uc, Kc, Pc = map(np.asarray, gps.controller_training_points(traj, ctrl, jnp.asarray(Xv), vmax))
    assert Xc.shape == (N * (R + 1), T, dx) and Kc.shape == (N * (R + 1), T, du, dx)
    for i in range(N):
        for r in range(R + 1):
            j = i * (R + 1) + r
            x = np.asarray(traj.X[i, :-1]) if r == 0 else Xv[i, r - 1]
            np.testing.assert_allclose(Xc[j], x)
            for t in range(T):
                u = np.asarray(traj.U[i, t]) + K[i, t] @ (x[t] - np.asarray(traj.X[i, t]))
                np.testing.assert_allclose(Uc[j, t], np.clip(u, -vmax, vmax), rtol=1e-12, atol=1e-12)
                np.testing.assert_array_equal(Kc[j, t], K[i, t])
                np.testing.assert_array_equal(Pc[j, t], P[i, t])


def test_relative_labels_against_numpy():
    """controller_training_points with pi_old (GPSConfig.relative_labels) against a float64
    NumPy loop on a nonlinear pi with its analytic Jacobian; and the closed form: a
    controller equal to pi_old's linearization (K = J, u_hat = pi_old(x_hat)) labels every
    point with pi_old's own command."""
    from gpsjax.control.controller import LinearGaussianController, Trajectory
    rng = np.random.default_rng()
    N, T, dx, du, R, vmax = 2, 4, 3, 2, 3, 5.0
    W = rng.normal(size=(du, dx))
    pi = lambda x, t: jnp.tanh(jnp.asarray(W) @ x) * (1.0 + t)
    pi_np = lambda x, t: np.tanh(W @ x) * (1.0 + t)
    jac_np = lambda x, t: (1.0 - np.tanh(W @ x) ** 2)[:, None] * W * (1.0 + t)
    Xh = rng.normal(size=(N, T + 1, dx))
    Xv = rng.normal(size=(N, R, T, dx))
    K = rng.normal(size=(N, T, du, dx))
    Uh = rng.normal(size=(N, T, du))
    P = np.broadcast_to(np.eye(du), (N, T, du, du))
    ctrl = lambda K: LinearGaussianController(K=jnp.asarray(K), k=jnp.zeros((N, T, du)), cov=jnp.asarray(P),
                                              chol_cov=jnp.asarray(P), inv_cov=jnp.asarray(P))
    traj = Trajectory(X=jnp.asarray(Xh), U=jnp.asarray(Uh))
    _, Uc, _, _ = map(np.asarray, gps.controller_training_points(traj, ctrl(K), jnp.asarray(Xv), vmax, pi))
    for i in range(N):
        for r in range(R + 1):
            for t in range(T):
                x = Xh[i, t] if r == 0 else Xv[i, r - 1, t]
                d = x - Xh[i, t]
                want = Uh[i, t] + K[i, t] @ d + pi_np(x, t) - pi_np(Xh[i, t], t) - jac_np(Xh[i, t], t) @ d
                np.testing.assert_allclose(Uc[i * (R + 1) + r, t], np.clip(want, -vmax, vmax),
                                           rtol=1e-12, atol=1e-12)
    J = np.stack([[jac_np(Xh[i, t], t) for t in range(T)] for i in range(N)])
    U0 = np.stack([[pi_np(Xh[i, t], t) for t in range(T)] for i in range(N)])
    still = Trajectory(X=jnp.asarray(Xh), U=jnp.asarray(U0))
    _, Uc, _, _ = map(np.asarray, gps.controller_training_points(still, ctrl(J), jnp.asarray(Xv), vmax, pi))
    for i in range(N):
        for r in range(1, R + 1):
            for t in range(T):
                np.testing.assert_allclose(Uc[i * (R + 1) + r, t], pi_np(Xv[i, r - 1, t], t), rtol=1e-12,
                                           atol=1e-12)
    # without pi_old the same controller asks for the linearization there instead
    _, Ul, _, _ = map(np.asarray, gps.controller_training_points(still, ctrl(J), jnp.asarray(Xv), vmax))
    assert np.abs(Ul - Uc).max() > 1e-2


def test_gps_config_names_bad_values():
    with pytest.raises(ValueError, match="policy_rollouts=9"):
        GPSConfig(policy_rollouts=9)
    with pytest.raises(ValueError, match="eta=0.5"):
        GPSConfig(eta=0.5, eta_min=1.0)
    with pytest.raises(ValueError, match="eta_factor"):
        GPSConfig(eta_factor=0.5)


# ----------------------------------------------------------------------------- results.json


def test_results_follow_the_schema(full, tmp):
    out = tmp / "full"
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk == json.loads(json.dumps(full))
    r = on_disk
    assert {"config", "iterations", "converged_iteration", "timing", "device", "versions",
            "generalization", "summary", "fills_g"} <= set(r)
    assert set(r["config"]) == {"rig", "task", "gps", "experiment"}
    assert r["config"]["rig"] == dataclasses.asdict(RIG)
    assert r["config"]["task"] == dataclasses.asdict(TASK)
    assert r["config"]["gps"]["dynamics"]["em_iters"] == 10
    assert r["config"]["gps"]["ilqg"]["alphas"] == list(GPS.ilqg.alphas)
    assert r["config"]["experiment"]["seeds"] == 1
    np.testing.assert_array_equal(r["fills_g"], TASK.fills)
    assert [row["iteration"] for row in r["iterations"]] == [1, 2, 3]
    for row in r["iterations"]:
        assert {"iteration", "errors_g", "mean_abs_error_g", "max_abs_error_g", "std_error_g",
                "cost", "wall_s"} <= set(row)
        e = np.asarray(row["errors_g"])
        assert e.shape == (TASK.num_conditions,) and isinstance(row["errors_g"][0], float)
        assert row["mean_abs_error_g"] == pytest.approx(np.mean(np.abs(e)), rel=1e-12)
        assert row["max_abs_error_g"] == pytest.approx(np.max(np.abs(e)), rel=1e-12)
        assert row["std_error_g"] == pytest.approx(np.std(e), rel=1e-12, abs=1e-12)
        assert isinstance(row["cost"], float) and math.isfinite(row["cost"])
        assert isinstance(row["wall_s"], float) and row["wall_s"] > 0
    within = [all(abs(x) <= 10 for x in row["errors_g"]) for row in r["iterations"]]
    conv = next((row["iteration"] for row, w in zip(r["iterations"], within) if w), None)
    assert r["converged_iteration"] == conv
    assert set(r["timing"]) == {"compile_s", "run_s"}
    assert all(isinstance(v, float) and v >= 0 for v in r["timing"].values())
    assert r["timing"]["run_s"] >= sum(row["wall_s"] for row in r["iterations"])
    assert isinstance(r["device"], str) and r["device"]
    assert {"jax", "flax", "optax", "orbax", "mujoco", "mjx", "numpy", "gpsjax"} <= set(r["versions"])
    assert all(isinstance(r["versions"][k], str) for k in ("jax", "flax", "orbax", "mjx", "gpsjax"))
    g = r["generalization"]
    assert len(g["fills_g"]) == len(g["errors_g"]) == EVAL
    np.testing.assert_array_equal(g["fills_g"], ex.eval_fill_values(TASK, EVAL))
    assert g["mean_abs_error_g"] == pytest.approx(np.mean(np.abs(g["errors_g"])), rel=1e-12)
    assert g["max_abs_error_g"] == pytest.approx(np.max(np.abs(g["errors_g"])), rel=1e-12)


def test_errors_csv_matches_results(full, tmp):
    with open(tmp / "full" / "errors.csv") as f:
        rows = list(csv.reader(f))
    N = TASK.num_conditions
    stats = ["mean_abs_error_g", "p90_abs_error_g", "max_abs_error_g", "within_tolerance", "converged"]
    assert rows[0] == ["iteration", "seed"] + [f"e_{c}" for c in range(N)] + [f"eval_{k}" for k in stats]
    assert len(rows) == 1 + len(full["iterations"])
    for line, it in zip(rows[1:], full["iterations"]):
        assert int(line[0]) == it["iteration"] and int(line[1]) == 0
        assert [float(x) for x in line[2:2 + N]] == it["errors_g"]  # repr: exact round trip
        want = [np.nan if it["eval"][k][0] is None else float(it["eval"][k][0]) for k in stats]
        np.testing.assert_equal([float(x) for x in line[2 + N:]], want)  # NaN: not yet measured
        ev = np.abs(np.asarray(it["eval_errors_g"], dtype=float))  # [N, D] (None -> NaN)
        assert ev.shape == (N, GPS.eval_draws)
        if np.all(np.isfinite(ev)):
            assert it["eval"]["mean_abs_error_g"][0] == pytest.approx(ev.mean(), rel=1e-12)
        else:
            assert it["eval"]["mean_abs_error_g"][0] is None and not it["eval"]["converged"][0]


def test_robustness_metrics_by_hand():
    """Two seeds, two conditions, four draws, counted by hand."""
    e = np.array([[[1.0, -2.0, 3.0, -4.0], [5.0, -6.0, 7.0, 9.0]],      # all within 10 g
                  [[0.0, 0.0, 0.0, 0.0], [20.0, -10.0, 10.5, np.nan]]])  # 2 out, 1 NaN
    r = ex.robustness(e)
    assert r["mean_abs_error_g"][0] == pytest.approx(37.0 / 8)
    assert r["max_abs_error_g"][0] == 9.0
    # the 90th percentile of |e| = 1..7, 9 (numpy's linear interpolation): 7 + 0.3 (9 - 7)
    assert r["p90_abs_error_g"][0] == pytest.approx(7.6)
    assert r["within_tolerance"] == [1.0, 5 / 8]  # 10.0 is inside, 10.5, 20 and NaN are not
    assert r["converged"] == [True, False]
    assert r["per_condition_mean_abs_g"][0] == [2.5, 6.75]
    assert np.isnan(r["mean_abs_error_g"][1])  # a NaN rollout is not hidden


def test_iteration_row_diagnostics_per_seed_by_hand():
    """The diagnostics of a row over seeds (their mean; the statuses' worst; the union of the
    nonfinite masks) and per seed (the same along each seed's conditions), by hand."""
    K, N, D = 2, 3, 2
    m = {"errors_g": np.zeros((K, N)), "cost": np.zeros(K), "eval_errors_g": np.ones((K, N, D)),
         "candidate_eval_errors_g": np.ones((K, N, D)),
         "accepted": np.array([True, False]),
         "kl": np.array([[1.0, 2.0, 3.0], [1e10, 0.0, 2e10]]),
         "ilqg_status": np.array([[0, 1, 0], [0, 0, 3]]),
         "nonfinite": np.array([0, 5])}
    row = ex.iteration_row(4, m, 1.0)
    d, p = row["diagnostics"], row["diagnostics_per_seed"]
    assert d["accepted"] == 0.5 and p["accepted"] == [1.0, 0.0]
    assert d["kl"] == pytest.approx((6.0 + 3e10) / 6) and p["kl"] == pytest.approx([2.0, 1e10])
    assert d["ilqg_status_max"] == 3 and p["ilqg_status_max"] == [1, 3]
    assert d["nonfinite"] == 5 and p["nonfinite"] == [0, 5]
    assert "errors_g" not in p and "eval_errors_g" not in p
    json.dumps(row)  # plain Python numbers


def test_checkpoints_kept_with_their_config(full, tmp):
    ckpt = tmp / "full" / "checkpoints"
    steps = sorted(int(p.name) for p in ckpt.iterdir() if p.name.isdigit())
    assert steps == [1, 2, 3]  # max_to_keep = 3
    saved = json.loads((ckpt / ex.CONFIG_FILE).read_text())
    assert saved == full["config"]
    mngr = ex._manager(ckpt, 3)
    state, hist = ex._restore(mngr, 3, ex.build_programs(RIG, TASK, GPS, 1).state_shape)
    mngr.close()
    assert int(state.iteration[0]) == 3
    assert hist["rows"] == full["iterations"]


def test_checkpoint_of_an_older_state_restores_upgraded(full, tmp, caplog):
    """A checkpoint written before GPSState had held_since and held_by_sample (as the older
    code wrote it: the same fields, by name, without them) restores with held_since = count,
    the value that reproduces the older code's fits, held_by_sample False, and every other
    field as saved; one lacking a field
    that no upgrade fills is refused by the field's name. Reading the metadata logs nothing."""
    import logging
    caplog.set_level(logging.WARNING)
    shape = ex.build_programs(RIG, TASK, GPS, 1).state_shape
    mngr = ex._manager(tmp / "full" / "checkpoints", 3)
    state, hist = ex._restore(mngr, 3, shape)
    mngr.close()
    fields = {f: getattr(state, f) for f in type(state).__dataclass_fields__}
    for drop, ok in ((("held_since", "held_by_sample"), True), (("held_cost",), False)):
        out = tmp / f"older_{drop[0]}"
        mngr = ex._manager(out, 3)
        ex._save(mngr, 3, {f: v for f, v in fields.items() if f not in drop}, hist)
        mngr.wait_until_finished()
        if ok:
            old, old_hist = ex._restore(mngr, 3, shape)
            np.testing.assert_array_equal(np.asarray(old.held_since), np.asarray(state.count))
            # no older policy was a sample step's (gps.sample_step_after)
            assert old.held_by_sample.shape == state.held_by_sample.shape
            assert old.held_by_sample.dtype == bool and not np.any(np.asarray(old.held_by_sample))
            assert old_hist == hist
            for f in fields:
                if f not in drop:
                    for a, b in zip(jax.tree.leaves(getattr(old, f)), jax.tree.leaves(getattr(state, f))):
                        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        else:
            with pytest.raises(ValueError, match="lacks the fields \\['held_cost'\\]"):
                ex._restore(mngr, 3, shape)
        mngr.close()
    assert not [r for r in caplog.records if "could not be restored" in r.getMessage()]


def test_figure3_written_and_drawn_from_the_results(full, tmp):
    for name in ("fig3a_errors.png", "fig3b_mean_std.png"):
        data = (tmp / "full" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    its = [r["iteration"] for r in full["iterations"]]
    e = np.asarray([r["errors_g"] for r in full["iterations"]])
    ax = plots.plot_errors(full).axes[0]
    for c in range(TASK.num_conditions):
        np.testing.assert_array_equal(ax.lines[c].get_xdata(), its)
        np.testing.assert_array_equal(ax.lines[c].get_ydata(), e[:, c])
    ax = plots.plot_mean_std(full).axes[0]
    np.testing.assert_allclose(ax.lines[0].get_ydata(), e.mean(axis=1), rtol=1e-12)


def test_figure3_with_seeds_shows_the_mean_over_seeds(two_seeds):
    e = np.asarray([r["errors_g"] for r in two_seeds["iterations"]])  # [I, K, N]
    ax = plots.plot_errors(two_seeds).axes[0]
    for c in range(TASK.num_conditions):
        np.testing.assert_allclose(ax.lines[c].get_ydata(), e[:, :, c].mean(axis=1), rtol=1e-12)
    ax = plots.plot_mean_std(two_seeds).axes[0]
    np.testing.assert_allclose(ax.lines[0].get_ydata(), e.reshape(len(e), -1).mean(axis=1), rtol=1e-12)


def test_history_ablation_figure(full, two_seeds, tmp):
    path = tmp / "ablation.png"
    fig = plots.plot_history_ablation({"a": full, "b": two_seeds}, path)
    ax = fig.axes[0]
    np.testing.assert_allclose(ax.lines[0].get_ydata(), [r["mean_abs_error_g"] for r in full["iterations"]])
    e2 = np.asarray([r["errors_g"] for r in two_seeds["iterations"]])  # [I, K, N]
    np.testing.assert_allclose(ax.lines[1].get_ydata(), np.abs(e2).mean(axis=(1, 2)))
    assert path.read_bytes()[:4] == b"\x89PNG"


# ----------------------------------------------------------------------------- resume, seeds


def test_resume_equals_an_uninterrupted_run(full, resumed):
    first, final, out = resumed
    assert [r["iteration"] for r in first["iterations"]] == [1, 2]
    assert [r["iteration"] for r in final["iterations"]] == [1, 2, 3]
    for a, b in zip(final["iterations"], full["iterations"]):
        assert a["errors_g"] == b["errors_g"]  # bitwise: same program, same state, same keys
        assert a["cost"] == b["cost"]
    assert final["generalization"]["errors_g"] == full["generalization"]["errors_g"]
    assert final["converged_iteration"] == full["converged_iteration"]
    # the first two rows came from the checkpoint, untouched
    assert final["iterations"][:2] == first["iterations"]


def test_checkpoint_every_keeps_every_nth_and_the_last_and_resumes_to_the_same(full, tmp):
    out = tmp / "every2"
    r = run(out, checkpoint_every=2)
    ckpt = out / "checkpoints"
    steps = lambda: sorted(int(p.name) for p in ckpt.iterdir() if p.name.isdigit())
    assert steps() == [2, 3] and r["checkpoint_every"] == 2 and full["checkpoint_every"] == 1
    assert [a["errors_g"] for a in r["iterations"]] == [b["errors_g"] for b in full["iterations"]]
    # killed after iteration 3 was computed but before it was saved: the resume recomputes it
    shutil.rmtree(ckpt / "3")
    again = run(out, checkpoint_every=2, resume=True)
    assert steps() == [2, 3]
    assert [a["errors_g"] for a in again["iterations"]] == [b["errors_g"] for b in full["iterations"]]
    assert again["generalization"]["errors_g"] == full["generalization"]["errors_g"]
    with pytest.raises(ValueError, match="checkpoint_every=0"):
        run(tmp / "every0", checkpoint_every=0)
    assert not (tmp / "every0").exists()


def test_resume_with_another_config_fails_and_writes_nothing(resumed):
    _, final, out = resumed
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*")}
    r = cli("--iterations", 4, "--out", out, "--resume", "--target", 90)
    assert r.exit_code != 0
    assert "another config" in r.output and "target_g" in r.output and "90" in r.output
    r = cli("--iterations", 4, "--out", out)  # no --resume: refuses to clobber
    assert r.exit_code != 0 and "--resume" in r.output
    r = cli("--iterations", 2, "--out", out, "--resume")  # behind the checkpoint
    assert r.exit_code != 0 and "iterations=2" in r.output
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == before


def test_seeds_vmapped_equal_single_seed_runs(full, seed1, two_seeds, tmp):
    np.testing.assert_array_equal(ex.seed_keys(5, 2)[1], jax.random.PRNGKey(6))
    rows = two_seeds["iterations"]
    assert np.shape(rows[0]["errors_g"]) == (2, TASK.num_conditions)
    assert two_seeds["seed_chunk"] is None and two_seeds["devices_used"] == 1  # all at once
    # K = 2 and K = 1 are two XLA programs whose batched reductions round differently
    # (~1e-16); the fits amplify that to ~1e-8 g in two iterations. A wrong key
    # derivation or a mixed-up seed axis would differ by grams.
    for i, row in enumerate(rows):
        e = np.asarray(row["errors_g"])
        np.testing.assert_allclose(e[0], full["iterations"][i]["errors_g"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(e[1], seed1["iterations"][i]["errors_g"], rtol=0, atol=1e-6)
        assert np.max(np.abs(e[0] - e[1])) > 1e-3  # the two seeds are different runs
        assert row["mean_abs_error_g"] == pytest.approx(np.mean(np.abs(e)), rel=1e-12)
        assert row["std_error_g"] == pytest.approx(np.std(e), rel=1e-12, abs=1e-12)
    s = two_seeds["summary"]
    assert isinstance(two_seeds["converged_iteration"], list) and len(two_seeds["converged_iteration"]) == 2
    assert s["converged_iteration"] == two_seeds["converged_iteration"]
    with open(tmp / "two" / "errors.csv") as f:
        lines = list(csv.reader(f))[1:]
    assert [(int(a[0]), int(a[1])) for a in lines] == [(1, 0), (1, 1), (2, 0), (2, 1)]


# ----------------------------------------------------------------------------- command line


@pytest.mark.parametrize("args, option, value", [
    (["--history", "0"], "--history", "0"),
    (["--fill-max", "5000"], "--fill-max", "5000"),
    (["--cup-radius", "-1"], "--cup-radius", "-1"),
    (["--seeds", "0"], "--seeds", "0"),
    (["--iterations", "0"], "--iterations", "0"),
    (["--target", "250"], "--target", "250"),
    (["--set", "gps.dynamics.num_components=0"], "--set", "0"),
    (["--set", "gps.no_such_field=1"], "--set", "no_such_field"),
    (["--seeds", "4", "--seed-chunk", "3"], "--seed-chunk", "3"),
])
def test_bad_value_exits_nonzero_and_writes_nothing(tmp, args, option, value):
    out = tmp / f"bad_{option.strip('-')}_{value}"
    r = runner.invoke(ex.app, ["--out", str(out), "--no-progress", *args])
    assert r.exit_code != 0
    assert option in r.output and value in r.output, r.output
    assert not out.exists()


def test_help_explains_every_option():
    r = runner.invoke(ex.app, ["--help"], env={"COLUMNS": "200"})
    assert r.exit_code == 0
    for opt in ("--iterations", "--seed ", "--seeds", "--history", "--conditions", "--target",
                "--fill-min", "--fill-max", "--cup-radius", "--cup-height", "--scale-window-min",
                "--scale-window-max", "--scale-noise", "--out", "--resume", "--eval-fills", "--set"):
        line = next(l for l in r.output.splitlines() if l.strip().startswith(opt.strip()))
        assert len(line.split(opt.strip(), 1)[1].strip()) > 10, line  # has a help text


# ----------------------------------------------------------------------------- pieces


def test_overrides_replace_nested_fields_and_name_bad_ones():
    rig, task, gps = ex.apply_overrides(RIG, TASK, GPS, ["gps.ilqg.alphas=[1, 0.5]", "rig.cup_radius_cm=5",
                                                         "gps.dynamics.prior_weighting=responsibility"])
    assert gps.ilqg.alphas == (1, 0.5) and rig.cup_radius_cm == 5.0 and isinstance(rig.cup_radius_cm, float)
    assert gps.dynamics.prior_weighting == "responsibility" and task == TASK
    with pytest.raises(ValueError, match="lam"):
        ex.apply_overrides(RIG, TASK, GPS, ["gps.lam=-1"])
    with pytest.raises(ValueError, match="SECTION"):
        ex.apply_overrides(RIG, TASK, GPS, ["gps.lam"])
    # one history length (GPSConfig.history): the old spelling task.history sets it alone,
    # as gps.cost.X still sets the task's cost weights
    _, t, g = ex.apply_overrides(RIG, TASK, GPSConfig(), ["task.history=2", "gps.cost.final_l2=2"])
    assert g.history == 2 and t.cost.final_l2 == 2.0 and t == dataclasses.replace(TASK, cost=t.cost)
    ex.validate(RIG, TASK, dataclasses.replace(GPS, history=3))  # nothing to disagree with
    with pytest.raises(ValueError, match="lam=\\{'a': 1\\}"):  # a JSON object is a value, not a section
        ex.apply_overrides(RIG, TASK, GPS, ['gps.lam={"a": 1}'])
    with pytest.raises(ValueError, match="no field 'nope'"):
        ex.apply_overrides(RIG, TASK, GPS, ["gps.policy_fit.nope=1"])
    # constrained pairs validate together, in either order
    for order in (["gps.initial_rollouts=1", "gps.policy_rollouts=1"],
                  ["gps.policy_rollouts=1", "gps.initial_rollouts=1"]):
        _, _, g = ex.apply_overrides(RIG, TASK, GPSConfig(), order)
        assert (g.initial_rollouts, g.policy_rollouts) == (1, 1)
    with pytest.raises(ValueError, match="policy_rollouts=5"):
        ex.apply_overrides(RIG, TASK, GPSConfig(), ["gps.initial_rollouts=1"])


def test_eval_fills_uniform_fixed_and_not_training_conditions():
    f = ex.eval_fill_values(TaskConfig(), 2000)
    np.testing.assert_array_equal(f, ex.eval_fill_values(TaskConfig(), 2000))
    assert f.min() >= 200 and f.max() <= 400
    assert np.min(np.abs(f[:, None] - TaskConfig().fills[None])) > 1e-6
    hist, _ = np.histogram(f, bins=4, range=(200, 400))
    assert np.all(np.abs(hist - 500) < 5 * math.sqrt(500 * 0.75))  # uniform, loosely


def _first_ref(flags, its):
    for f, i in zip(flags, its):
        if f:
            return i
    return None


def _stays_ref(flags, its):
    best = None
    for j in range(len(flags)):
        if all(flags[j:]):
            return its[j]
    return best


def test_summarize_against_a_loop_reference():
    rng = np.random.default_rng(0)
    I, K, N = 12, 3, 4
    e = rng.normal(0, 1, (I, K, N)) * np.linspace(40, 2, I)[:, None, None]
    res = {"config": {"experiment": {"seeds": K, "seed": 0}},
           "iterations": [{"iteration": i + 1, "errors_g": e[i].tolist()} for i in range(I)]}
    s = ex.summarize(res, tolerance=10.0, by=8)
    its = list(range(1, I + 1))
    for k in range(K):
        ok = [all(abs(x) <= 10 for x in e[i, k]) for i in range(I)]
        sd = [float(np.std(e[i, k])) < 10 for i in range(I)]
        assert s["converged_iteration"][k] == _first_ref(ok, its)
        assert s["converged_stays_iteration"][k] == _stays_ref(ok, its)
        assert s["std_below_tol_iteration"][k] == _first_ref(sd, its)
        assert s["std_below_tol_stays_iteration"][k] == _stays_ref(sd, its)
        assert s["final_max_abs_error_g"][k] == pytest.approx(np.abs(e[-1, k]).max())
    assert s["seeds_converged_by"]["seeds"] == sum(
        c is not None and c <= 8 for c in s["converged_iteration"])
    one = ex.summarize({"config": res["config"],
                        "iterations": [{"iteration": i + 1, "errors_g": e[i, 1].tolist()} for i in range(I)]})
    assert one["converged_iteration"] == s["converged_iteration"][1]  # a scalar when K = 1


def test_atomic_write_leaves_the_old_file_on_failure(tmp, monkeypatch):
    path = tmp / "atomic.json"
    ex.write_json(path, {"a": 1})
    def boom(*a):
        raise OSError("disk full")
    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        ex.write_json(path, {"a": 2})
    assert json.loads(path.read_text()) == {"a": 1}
    assert [p.name for p in tmp.iterdir() if p.name.startswith(".atomic")] == []


# ----------------------------------------------------------------------------- issue 15: hard to break
# One test per point of the issue; each fails on the code before it. They reuse the
# compiled programs of the runs above (same configuration), so they compile nothing new.

def _strict(text):
    """json.loads that refuses NaN and Infinity."""
    def bad(c):
        raise ValueError(f"non-standard JSON constant {c}")
    return json.loads(text, parse_constant=bad)


def _tree(out):
    return sorted(str(p.relative_to(out)) for p in out.rglob("*")) if out.exists() else None


def test_1_second_run_into_a_held_folder_is_refused_and_the_first_intact(full, tmp, monkeypatch):
    """While a run holds --out, a second exits non-zero at once naming the holder; the
    first ends with exactly the uninterrupted run's results and leaves no lock."""
    import time as _time
    out = tmp / "locked"
    write = ex.write_outputs
    second, calls = [], []

    def write_outputs(o, results):
        calls.append(len(results["iterations"]))
        if not second:  # the first run holds the lock now: start a second one into out
            t0 = _time.perf_counter()
            second.append((cli("--iterations", 3, "--eval-fills", EVAL, "--no-figures", "--out", out),
                           _time.perf_counter() - t0))
            _time.sleep(0.3)  # and make this write look expensive (a long run's big file)
        write(o, results)

    monkeypatch.setattr(ex.loop, "write_outputs", write_outputs)
    res = run(out)
    r2, dt = second[0]
    assert r2.exit_code != 0 and dt < 10, r2.output
    assert "in use" in r2.output and str(os.getpid()) in r2.output, r2.output
    on_disk = _strict((out / "results.json").read_text())
    assert [row["errors_g"] for row in on_disk["iterations"]] == [row["errors_g"] for row in full["iterations"]]
    assert on_disk["generalization"]["errors_g"] == full["generalization"]["errors_g"]
    assert res["status"] == "done" and not (out / ex.LOCK_FILE).exists()
    assert ex.checkpoint_steps(out / "checkpoints") == [1, 2, 3]
    # item 7: a write that costs more than 5 % of the time since the last is skipped
    # (results.json is not rewritten whole after every iteration of a long run); the
    # final write always happens
    assert calls[0] == 1 and calls[-1] == 3 and len(calls) < 4, calls


def test_1_lock_of_another_host_is_reported_with_the_command_to_clear_it(tmp):
    out = tmp / "foreign_lock"
    out.mkdir()
    (out / ex.LOCK_FILE).write_text(json.dumps({"pid": 1, "host": "elsewhere", "started": "x"}))
    before = _tree(out)
    r = cli("--iterations", 1, "--out", out)
    assert r.exit_code != 0 and "elsewhere" in r.output and f"rm '{out / ex.LOCK_FILE}'" in r.output, r.output
    assert _tree(out) == before


@pytest.mark.parametrize("value, parsed", [("false", False), ("False", False), ("true", True),
                                           ("TRUE", True), ("0", None), ("1", None), ('"no"', None),
                                           ("no", None), ('"False"', False)])
def test_2_booleans_are_parsed_as_booleans_or_refused(value, parsed):
    item = f"gps.reject_worse={value}"
    if parsed is None:
        with pytest.raises(ValueError, match="reject_worse.*true or false"):
            ex.apply_overrides(RIG, TASK, GPS, [item])
    else:
        _, _, g = ex.apply_overrides(RIG, TASK, GPS, [item])
        assert g.reject_worse is parsed
    # the same field from Python
    for bad in ("False", 0, 1, None):
        with pytest.raises(ValueError, match="reject_worse"):
            GPSConfig(reject_worse=bad)
    with pytest.raises(ValueError, match="shared_prior"):
        ex.apply_overrides(RIG, TASK, GPS, ["gps.dynamics.shared_prior=0"])


def test_2_boolean_on_the_command_line(tmp):
    out = tmp / "bool_cli"
    r = runner.invoke(ex.app, ["--out", str(out), "--no-progress", "--set", "gps.reject_worse=0"])
    assert r.exit_code != 0 and "reject_worse" in r.output and "true or false" in r.output, r.output
    assert not out.exists()


def test_many_seeds_sets_its_four_settings_and_set_comes_after(tmp, monkeypatch):
    """--many-seeds: float32 steps and noise, minibatches of 512, 2 eval draws; a --set of the
    same field wins; without it the defaults (float64, 1,024 rows, 8 draws). Checked on the
    configs the run would get."""
    from gpsjax.experiment import cli

    class Stop(Exception):
        pass

    got = []

    def run_experiment(rig_cfg, task_cfg, gps_cfg, **kw):
        got.append(gps_cfg)
        raise Stop

    monkeypatch.setattr(cli, "run_experiment", run_experiment)
    for args in (["--many-seeds"], ["--many-seeds", "--set", "gps.eval_draws=4"], []):
        r = runner.invoke(ex.app, ["--out", str(tmp / "many"), "--no-progress", "--no-compilation-cache", *args])
        assert isinstance(r.exception, Stop), r.output
    assert [(g.policy_fit.step_dtype, g.policy_fit.sample_dtype, g.policy_fit.batch_size, g.eval_draws)
            for g in got] == [("float32", "float32", 512, 2), ("float32", "float32", 512, 4),
                              ("float64", "float64", 1024, 8)]
    assert len(ex.MANY_SEEDS) == 4 and not (tmp / "many").exists()


def _poisoned_programs(monkeypatch, at: int, poison):
    """build_programs whose iteration gets poison(state) as its input on call number `at`."""
    build = ex.build_programs

    def build_programs(*a, **kw):
        progs = build(*a, **kw)
        calls = [0]

        def iteration(state):
            calls[0] += 1
            return progs.iteration(poison(state) if calls[0] == at else state)

        return dataclasses.replace(progs, iteration=iteration)

    monkeypatch.setattr(ex.loop, "build_programs", build_programs)


def _nan_rollout(state):  # one NaN in a valid rollout of the data the dynamics are fitted to
    return state.replace(X=state.X.at[0, 0, 0, 1, 0].set(jnp.nan))


def _nan_policy_fit(state):  # the optimizer's moments NaN: the policy fit's result is NaN
    return state.replace(opt_state=jax.tree.map(
        lambda a: a * jnp.nan if jnp.issubdtype(a.dtype, jnp.floating) else a, state.opt_state))


def test_3_nan_in_the_rollouts_is_flagged_and_stops_the_cli(tmp, full, monkeypatch):
    out = tmp / "nan_rollouts"
    _poisoned_programs(monkeypatch, 1, _nan_rollout)
    r = cli("--iterations", 3, "--eval-fills", EVAL, "--no-figures", "--out", out)
    assert r.exit_code == 3, r.output
    assert "iteration 1: non-finite rollouts" in r.output and "--keep-going" in r.output, r.output
    res = _strict((out / "results.json").read_text())
    row = res["iterations"][-1]
    assert res["status"] == "stopped" and res["stopped"]["iteration"] == 1
    assert row["status"] == "nonfinite" and row["nonfinite"][:2] == ["rollouts", "dynamics"]
    assert row["diagnostics"]["dynamics_status_max"] >= 2  # niw.STATUS_NONFINITE_DATA
    # stopped before its first checkpoint: nothing of the run's but its record is left
    assert ex.checkpoint_steps(out / "checkpoints") == [] and not (out / "checkpoints").exists()
    assert not (out / ex.LOCK_FILE).exists()


def test_3_nan_in_the_policy_fit_is_flagged_stops_and_keeps_the_last_good_checkpoint(tmp, full, monkeypatch):
    out = tmp / "nan_policy"
    _poisoned_programs(monkeypatch, 2, _nan_policy_fit)
    r = cli("--iterations", 3, "--eval-fills", EVAL, "--no-figures", "--out", out)
    assert r.exit_code == 3, r.output
    assert "iteration 2: non-finite policy_params" in r.output, r.output
    assert "latest checkpoint is iteration 1" in r.output, r.output
    res = _strict((out / "results.json").read_text())
    assert [row["status"] for row in res["iterations"]] == ["ok", "nonfinite"]
    assert res["iterations"][1]["diagnostics"]["policy_fit_status_max"] == 3  # fit.STATUS_NONFINITE
    assert res["iterations"][0]["errors_g"] == full["iterations"][0]["errors_g"]
    assert ex.checkpoint_steps(out / "checkpoints") == [1]  # the state before the bad iteration


def test_3_keep_going_records_nonfinite_as_null_with_a_status(tmp, full, monkeypatch):
    out = tmp / "nan_keep_going"
    _poisoned_programs(monkeypatch, 1, _nan_rollout)
    r = cli("--iterations", 2, "--eval-fills", 0, "--no-figures", "--out", out, "--keep-going")
    assert r.exit_code == 0, r.output
    assert "iteration 1: non-finite rollouts" in r.output, r.output
    text = (out / "results.json").read_text()
    res = _strict(text)  # strict JSON: no NaN tokens
    assert "NaN" not in text and res["status"] == "done"
    assert res["iterations"][0]["status"] == "nonfinite"
    assert ex.checkpoint_steps(out / "checkpoints") == [1, 2]
    # a non-finite number is null beside its status, the summary stays computable
    assert ex.finite_or_none({"a": [1.0, float("nan")], "b": float("inf")}) == {"a": [1.0, None], "b": None}


def _copy_run(src, dst):
    import shutil
    shutil.copytree(src, dst)
    return dst


def _delete_state(ckpt):
    import shutil
    shutil.rmtree(ckpt / "state")


def _truncate_state(ckpt):
    for p in (ckpt / "state").rglob("*"):
        if p.is_file():
            with open(p, "r+b") as f:
                f.truncate(p.stat().st_size // 3)


def _garble_metadata(ckpt):
    (ckpt / "history" / "metadata").write_text("{garbage")


@pytest.mark.parametrize("damage", [_delete_state, _truncate_state, _garble_metadata])
def test_4_resume_falls_back_past_a_damaged_latest_checkpoint(full, tmp, damage):
    out = _copy_run(tmp / "full", tmp / f"damaged_{damage.__name__}")
    damage(out / "checkpoints" / "3")
    (out / ".errors.csv.stale.tmp").write_text("left by a kill")  # item 7
    r = cli("--iterations", 3, "--eval-fills", EVAL, "--no-figures", "--out", out, "--resume")
    assert r.exit_code == 0, r.output
    assert f"checkpoint '{out / 'checkpoints' / '3'}' fails to restore" in r.output, r.output
    assert "falling back to the newest intact checkpoint, iteration 2" in r.output, r.output
    res = _strict((out / "results.json").read_text())
    assert [row["errors_g"] for row in res["iterations"]] == [row["errors_g"] for row in full["iterations"]]
    assert res["generalization"]["errors_g"] == full["generalization"]["errors_g"]
    assert (out / "errors.csv").read_bytes() == (tmp / "full" / "errors.csv").read_bytes()
    assert (out / ex.DAMAGED_DIR / "3").is_dir() and ex.checkpoint_steps(out / "checkpoints") == [1, 2, 3]
    assert not list(out.glob(".*.tmp"))


def test_4_damaged_config_file_is_named(full, tmp):
    out = _copy_run(tmp / "full", tmp / "damaged_config")
    (out / "checkpoints" / ex.CONFIG_FILE).write_text("")
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*")}
    r = cli("--iterations", 4, "--eval-fills", EVAL, "--no-figures", "--out", out, "--resume")
    assert r.exit_code != 0 and ex.CONFIG_FILE in r.output and "damaged" in r.output, r.output
    assert "Traceback" not in r.output
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == before


@pytest.mark.parametrize("args, option", [
    (["--seed", str(2**64)], "--seed"),  # beyond int64
    (["--seed", str(2**32)], "--seed"),  # beyond the evaluation keys' fold_in (uint32)
    (["--seeds", "2", "--seed", str(2**32 - 1)], "--seed"),
    (["--history", "100000"], "--history"),  # a 38 TB allocation after the compile
    (["--horizon", "1000000000"], "--horizon"),
    (["--cup-radius", "1e200"], "--cup-radius"),
    (["--scale-noise", "1e200"], "--scale-noise"),  # NaN costs every iteration
    (["--iterations", "100000"], "--iterations"),
    (["--set", "rig.gravity_cm_s2=1e300"], "--set"),
])
def test_5_bad_values_refused_before_the_compile_with_nothing_written(tmp, args, option):
    import time as _time
    out = tmp / f"bad5_{option.strip('-')}_{len(args)}_{args[-1][:12]}"
    t0 = _time.perf_counter()
    r = runner.invoke(ex.app, ["--out", str(out), "--no-progress", *args])
    assert r.exit_code != 0 and _time.perf_counter() - t0 < 10, r.output
    assert option in r.output and "Traceback" not in r.output, r.output
    assert not out.exists()


def test_5_out_a_file_or_under_a_file_is_refused(tmp):
    f = tmp / "a_file"
    f.write_text("mine")
    for out in (f, f / "sub"):
        r = runner.invoke(ex.app, ["--out", str(out), "--no-progress"])
        assert r.exit_code != 0 and "--out" in r.output and "file" in r.output, r.output
    assert f.read_text() == "mine" and sorted(p.name for p in tmp.glob("a_file*")) == ["a_file"]


def test_6_a_run_failing_before_its_first_checkpoint_leaves_the_folder_as_found(tmp, full, monkeypatch):
    out = tmp / "fails_early"
    save = ex._save

    def boom(*a):
        raise RuntimeError("disk gone")

    monkeypatch.setattr(ex.loop, "_save", boom)
    with pytest.raises(RuntimeError, match="disk gone"):
        run(out, iterations=1, eval_fills=0)
    assert not out.exists()  # made by the run, removed again
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(RuntimeError, match="disk gone"):
        run(out, iterations=1, eval_fills=0)
    assert _tree(out) == ["notes.txt"]
    # a leftover config of a run without checkpoints (one killed before its first) does
    # not block a plain rerun, nor a --resume with another config
    (out / "checkpoints").mkdir()
    (out / "checkpoints" / ex.CONFIG_FILE).write_text(json.dumps({"other": "config"}))
    monkeypatch.setattr(ex.loop, "_save", save)
    res = run(out, iterations=1, eval_fills=0)
    assert [r["errors_g"] for r in res["iterations"]] == [full["iterations"][0]["errors_g"]]


def test_7_a_set_error_names_only_the_bad_override():
    with pytest.raises(ValueError) as e:
        ex.apply_overrides(RIG, TASK, GPS, ["gps.inner_steps=2", "gps.lam=-1", "gps.eta_max=2000"])
    assert "gps.lam=-1" in str(e.value) and "inner_steps" not in str(e.value) and "eta_max" not in str(e.value)
    with pytest.raises(ValueError) as e:
        ex.apply_overrides(RIG, TASK, GPS, ["gps.inner_steps=2", "gps.dynamics.em_iters=0"])
    assert "em_iters=0" in str(e.value) and "inner_steps" not in str(e.value)


KILL_DRIVER = r'''
import os, signal, sys
from gpsjax import experiment as ex
from gpsjax.experiment import loop  # the run loop's module: what it calls is patched there

point = os.environ.get("GPSJAX_TEST_KILL_AT", "")
die = lambda: os.kill(os.getpid(), signal.SIGKILL)
save = ex._save
if point == "before_first_checkpoint":  # the config and the lock written, the compile begun
    loop.build_programs = lambda *a, **kw: die()
elif point == "during_checkpoint_write":  # iteration 1 checkpointed and written, orbax's
    # async write of iteration 2 under way
    def _save(mngr, step, *a):
        save(mngr, step, *a)
        if step == 2:
            die()
    loop._save = _save
elif point == "during_final_evaluation":
    loop.eval_fill_values = lambda *a: die()
ex.app(sys.argv[1:], prog_name="pour")
'''


def test_kill_9_at_three_points_resumes_to_the_uninterrupted_results(tmp, full):
    """kill -9 before the first checkpoint (a plain rerun accepts the folder), during a
    checkpoint's write (iteration 1 checkpointed and written: the state a kill between
    iterations leaves, and a half-written one after it) and during the final evaluation;
    the last --resume ends with the uninterrupted run's results, errors.csv byte for byte.
    (Each child traces the programs again, a minute of the suite's time on the CI machine:
    a kill between iterations, once a point of its own, is the second point's state.)"""
    import signal
    import subprocess
    import sys
    from conftest import _CACHE
    driver = tmp / "kill_driver.py"
    driver.write_text(KILL_DRIVER)
    out = tmp / "killed"
    # the tests' compilation cache (conftest): the children load the programs `full` compiled
    base = [sys.executable, str(driver), *TINY_ARGS, "--iterations", "3", "--eval-fills", str(EVAL),
            "--no-figures", "--out", str(out), "--cache-dir", _CACHE]
    env = dict(os.environ)
    for point, resume in (("before_first_checkpoint", False), ("during_checkpoint_write", False),
                          ("during_final_evaluation", True)):
        p = subprocess.run(base + (["--resume"] if resume else []), env={**env, "GPSJAX_TEST_KILL_AT": point},
                           capture_output=True, text=True, timeout=600)
        assert p.returncode == -signal.SIGKILL, (point, p.returncode, p.stderr[-3000:])
        assert (out / ex.LOCK_FILE).exists()  # the dead process's lock stays behind ...
        if point == "before_first_checkpoint":  # ... with the config of a run without checkpoints
            assert (out / "checkpoints" / ex.CONFIG_FILE).exists()
            assert ex.checkpoint_steps(out / "checkpoints") == []
        if point == "during_checkpoint_write":  # ... and is taken over as stale
            assert "stale" in p.stderr, p.stderr[-3000:]
            assert 1 in ex.checkpoint_steps(out / "checkpoints")
    assert ex.checkpoint_steps(out / "checkpoints")[-1] == 3
    (out / ".results.json.killed.tmp").write_text("{")  # what a kill during a write leaves
    r = cli("--iterations", 3, "--eval-fills", EVAL, "--no-figures", "--out", out, "--resume")
    assert r.exit_code == 0, r.output
    res = _strict((out / "results.json").read_text())
    for a, b in zip(res["iterations"], full["iterations"], strict=True):
        assert a["errors_g"] == b["errors_g"] and a["cost"] == b["cost"]
    assert res["generalization"]["errors_g"] == full["generalization"]["errors_g"]
    assert (out / "errors.csv").read_bytes() == (tmp / "full" / "errors.csv").read_bytes()
    assert not (out / ex.LOCK_FILE).exists() and not list(out.glob(".*.tmp"))


def test_upgrade_config_reads_absent_fields_as_before_them():
    """A config recorded before gps.sample_held, gps.exact_history and gps.dynamics.mean
    existed reads as the run did without them; recorded values are kept."""
    old = {"rig": {}, "task": {"history": 2}, "gps": {"lam": 3.0, "dynamics": {"m": 2.0}}}
    new = ex.upgrade_config(old)
    assert new["gps"]["sample_held"] is False and new["gps"]["exact_history"] is False
    assert new["gps"]["dynamics"] == {"m": 2.0, "mean": "posterior", "components_from": 0.0}
    assert new["gps"]["history"] == 2 and "history" not in new["task"]
    assert old["gps"]["dynamics"] == {"m": 2.0}  # the input is not changed
    kept = ex.upgrade_config({"task": {}, "gps": {"dynamics": {"mean": "empirical"}, "sample_held": True}})
    assert kept["gps"]["dynamics"]["mean"] == "empirical" and kept["gps"]["sample_held"] is True
    from gpsjax.config import from_json
    assert from_json(gps.GPSConfig, new["gps"]).dynamics.mean == "posterior"
    # the task's later fields: the full-speed initial PID and no flow price, unless recorded
    assert new["task"]["pid_max_velocity"] is None and new["task"]["cost"] == {"flow": 0.0}
    t = from_json(TaskConfig, ex.upgrade_config({"task": {"cost": {"final_l2": 2.0}}, "gps": {}})["task"])
    assert t.pid_max_velocity is None and t.cost.flow == 0.0 and t.cost.final_l2 == 2.0
    t = from_json(TaskConfig, ex.upgrade_config({"task": {"pid_max_velocity": 0.2, "cost": {"flow": 0.3}},
                                                  "gps": {}})["task"])
    assert (t.pid_max_velocity, t.cost.flow) == (0.2, 0.3)
