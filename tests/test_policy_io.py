"""A trained policy as a thing: load_policy, evaluate.py, the pour animation, the NumPy export.

One tiny run (the configuration of tests/test_experiment.py, 2 iterations) is shared by
the module; the rollouts of its policy and both baselines are made once, in one program
of the same shape as the evaluate.py call below, so the file compiles few programs.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

import gpsjax
from gpsjax import animation
from gpsjax import evaluate as ev
from gpsjax import experiment as ex
from gpsjax import history
import notebook_utils as nbu
from conftest import experiment_script, xla_flags_with_devices
from gpsjax.policy import init_policy, policy_apply
from gpsjax.policy import numpy_policy
from gpsjax.rig.rig import make_rig, rollout
from gpsjax.trained import IncompatibleCheckpoint, TrainedPolicy, load_policy, restore_state

REPO = Path(__file__).resolve().parents[1]
RIG, TASK, GPS = nbu.gps_configs(small=True)
ITERATIONS, EVAL = 2, 4
DRAWS = 2
runner = CliRunner()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny run: 2 iterations, seed 0, checkpoints of both, 4 generalization fills."""
    out = tmp_path_factory.mktemp("policy_io") / "run"
    results = ex.run_experiment(RIG, TASK, GPS, iterations=ITERATIONS, seed=0, out=out,
                                eval_fills=EVAL, progress=False, figures=False)
    return out, results


def _iteration_keys(run_dir, iteration: int, N: int):
    """The rig keys [N, 2] of iteration i's evaluation rollouts, from checkpoint i - 1's key:
    gps.iteration splits state.key into (dyn, fit, roll, next), policy_rollouts splits roll
    into (eval, noisy) and eval over [N, 1] (as rollout_conditions splits it over N)."""
    key = jnp.asarray(restore_state(run_dir, iteration - 1)["key"][0])
    k_eval = jax.random.split(jax.random.split(key, 4)[2])[0]
    return jax.random.split(k_eval, N)


@pytest.fixture(scope="module")
def recorded(run):
    """The loaded policy, PID and OnsetPour on the 3 training fills (keys of the last
    iteration's evaluation) + the 4 generalization fills (its keys): draw 0; draw 1 other keys."""
    out, results = run
    policy = load_policy(out)
    gen = results["generalization"]
    fills = np.concatenate([TASK.fills, gen["fills_g"]])
    ctrls = [policy, *ev.baseline_controllers(policy.rig_cfg, policy.task_cfg).values()]
    r = ev.rollout_controllers(make_rig(policy.rig_cfg, policy.task_cfg), ctrls, fills, _recorded_keys(out))
    return policy, fills, jax.tree.map(np.asarray, r)


def _recorded_keys(out):
    """`recorded`'s rig keys [2, N + EVAL, 2]: draw 0 the run's (the last iteration's
    evaluation, then the generalization test's), draw 1 other keys."""
    ekey = jax.random.fold_in(jax.random.PRNGKey(ex.EVAL_KEY_SEED), 0)
    draw0 = jnp.concatenate([_iteration_keys(out, ITERATIONS, TASK.num_conditions), jax.random.split(ekey, EVAL)])
    return jnp.stack([draw0, ev.draw_keys(99, 1, draw0.shape[0])[0]])


# ----------------------------------------------------------------------------- load_policy


def test_load_policy_carries_its_config(run):
    out, results = run
    p = gpsjax.load_policy(out)
    assert isinstance(p, TrainedPolicy)
    assert (p.history, p.iteration, p.seed) == (GPS.history, ITERATIONS, 0)
    assert p.rig_cfg == RIG and p.task_cfg == TASK
    assert p.config == results["config"] and p.run_dir == out
    assert p.params.dx == 4 * GPS.history and p.params.du == 1
    p1 = load_policy(out, step=1)
    assert p1.iteration == 1
    raw = restore_state(out, 1)["params"]
    np.testing.assert_array_equal(p1.params.x_mean, raw["x_mean"][0])
    np.testing.assert_array_equal(p1.params.net["params"]["out"]["kernel"],
                                  raw["net"]["params"]["out"]["kernel"][0])


def test_load_policy_gives_the_errors_the_run_recorded(run, recorded):
    """The loaded policy, rolled out with the run's keys, pours what results.json says:
    the last iteration's errors and the generalization errors."""
    _, results = run
    _, _, r = recorded
    N = TASK.num_conditions
    err = r.error[0, 0]  # the policy, draw 0
    # bitwise equal on the machine this was written on; batching may round differently elsewhere
    np.testing.assert_allclose(err[:N], results["iterations"][-1]["errors_g"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(err[N:], results["generalization"]["errors_g"], rtol=0, atol=1e-9)
    assert np.max(np.abs(err[:N] - err[N:N + 3])) > 1e-3  # not trivially equal numbers


def test_controllers_meet_the_same_delay_draws(recorded):
    """Every controller of one rollout_controllers call meets the same scale noise (its
    reading at t = 0), and another draw meets another."""
    _, _, r = recorded
    remaining0 = r.S[:, :, :, 0, 1]  # [C, D, N]: target - the first noisy reading
    for c in range(1, remaining0.shape[0]):
        np.testing.assert_array_equal(remaining0[c], remaining0[0])
    assert not np.array_equal(r.error[:, 0], r.error[:, 1])
    np.testing.assert_array_equal(ev.draw_keys(3, 2, 5)[1], jax.random.split(jax.random.PRNGKey(4), 5))


def test_select_policy_runs_the_chosen_controller(recorded):
    policy = recorded[0]
    ctrls = [policy, *ev.baseline_controllers(policy.rig_cfg, policy.task_cfg).values()]
    s, key = jnp.array([0.3, 60.0, 2.0, 240.0]), jax.random.PRNGKey(1)
    for i, c in enumerate(ctrls):
        init, pol = ev.select_policy(ctrls, i)
        carry, u = pol(init(), s, 0, key)
        want_carry, want_u = c(c.init(), s, 0, key)
        np.testing.assert_array_equal(u, want_u)
        for a, b in zip(jax.tree.leaves(carry[i]), jax.tree.leaves(want_carry)):
            np.testing.assert_array_equal(a, b)


def test_rollout_controllers_traces_once_for_a_rig_and_its_controllers(run, recorded, monkeypatch):
    """rollout_controllers keeps its program for the rig (its configs and model) and the
    controllers' kinds: on a new make_rig of the same configs, with other weights, it traces
    nothing, the policy's rollouts follow its new weights and the baselines' are the same
    numbers. A rig whose model differs is another program's."""
    policy, fills, r = recorded
    traced = []
    monkeypatch.setattr(ev, "rollout", lambda *a: traced.append(a) or rollout(*a))
    halved = dataclasses.replace(policy, params=policy.params.replace(
        net=jax.tree.map(lambda a: 0.5 * a, policy.params.net)))
    ctrls = [halved, *ev.baseline_controllers(policy.rig_cfg, policy.task_cfg).values()]
    rig = make_rig(policy.rig_cfg, policy.task_cfg)
    again = jax.tree.map(np.asarray, ev.rollout_controllers(rig, ctrls, fills, _recorded_keys(run[0])))
    assert not traced
    np.testing.assert_array_equal(again.error[1:], r.error[1:])
    assert np.max(np.abs(again.U[0] - r.U[0])) > 1e-3
    heavier = rig.replace(model=jax.tree.map(lambda a: a * 1.01 if jnp.issubdtype(a.dtype, jnp.floating) else a,
                                             rig.model))
    assert ev._rig_key(heavier) != ev._rig_key(rig) == ev._rig_key(make_rig(policy.rig_cfg, policy.task_cfg))


def test_kept_programs_are_the_newest_and_an_unhashable_key_is_not_kept(monkeypatch):
    monkeypatch.setattr(ev, "_PROGRAMS", type(ev._PROGRAMS)())
    made = []
    make = lambda: made.append(1) or (lambda x, n=len(made): x + n)  # the n-th program made adds n
    first = ev._program(("a",), make)
    assert ev._program(("a",), make) is first and len(made) == 1
    for k in range(ev.MAX_PROGRAMS):
        ev._program(("b", k), make)
    assert ("a",) not in ev._PROGRAMS and len(ev._PROGRAMS) == ev.MAX_PROGRAMS  # the oldest went
    assert ev._program(("c", [1]), make) is not ev._program(("c", [1]), make)
    assert ("c", [1]) not in list(ev._PROGRAMS) and float(first(1.0)) == 2.0


def test_act_keeps_its_history_like_the_rig_policy(recorded):
    """act() on the raw observations of a rollout gives that rollout's commands."""
    policy, _, r = recorded
    for n in range(2):
        S, U = r.S[0, 0, n], r.U[0, 0, n]
        policy.reset()
        got = np.stack([policy.act(s) for s in S[:-1]])
        np.testing.assert_allclose(got, U, rtol=0, atol=1e-12)
        X = history.augment(jnp.asarray(S), policy.history)[:-1]
        np.testing.assert_allclose(np.clip(policy.apply(X), -1, 1), U, rtol=0, atol=1e-12)
    policy.reset()
    assert policy.act(S[3]).shape == (1,)
    assert np.array_equal(policy._actor.history, np.tile(S[3], (policy.history, 1)))
    with pytest.raises(ValueError, match="shape \\(4,\\)"):
        policy.act(np.zeros(5))


def test_load_policy_errors_name_the_problem(run, tmp_path):
    out, _ = run
    with pytest.raises(FileNotFoundError, match="no run at"):
        load_policy(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="not a run directory"):
        load_policy(tmp_path)
    with pytest.raises(ValueError, match="seed=1: .* has seed 0"):
        load_policy(out, seed=1)
    with pytest.raises(ValueError, match="step=7: .* iterations 1, 2"):
        load_policy(out, step=7)
    bad = tmp_path / "bad"
    shutil.copytree(out / "checkpoints", bad / "checkpoints")
    shutil.copy(out / "results.json", bad / "results.json")
    cfg_file = bad / "checkpoints" / ex.CONFIG_FILE
    cfg = json.loads(cfg_file.read_text())
    # a config from a version whose rig has another field
    cfg_file.write_text(json.dumps({**cfg, "rig": {**cfg["rig"], "cup_radius": 4.0}}))
    with pytest.raises(IncompatibleCheckpoint, match="does not build.*made by gpsjax.*cup_radius"):
        load_policy(bad)
    # arrays of another shape than the config says (history 3: dx = 12, the checkpoint's 8)
    cfg_file.write_text(json.dumps({**cfg, "gps": {**cfg["gps"], "history": 3}}))
    with pytest.raises(IncompatibleCheckpoint, match="hidden.kernel has shape \\(1, 8, 8\\)"):
        load_policy(bad)
    # no policy where this version keeps it: a state without params
    cfg_file.write_text(json.dumps(cfg))
    shutil.rmtree(bad / "checkpoints" / "2" / "state")
    with pytest.raises(IncompatibleCheckpoint, match="checkpoint 2 could not be read"):
        load_policy(bad)
    cfg_file.write_text("{not json")
    with pytest.raises(IncompatibleCheckpoint, match="not a config"):
        load_policy(bad)


_SHARDED_COPY = """
import json, sys
from pathlib import Path
import jax, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from gpsjax import experiment as ex
from gpsjax.trained import restore_state
src, dst, step = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
assert len(jax.devices()) == 2, jax.devices()
state = restore_state(src, step)
mesh = Mesh(np.array(jax.devices()), ("seeds",))
two = jax.tree.map(lambda a: jax.device_put(np.concatenate([np.asarray(a), 2 * np.asarray(a)]),
                                            NamedSharding(mesh, P("seeds"))), state)
cfg = json.loads((src / "checkpoints" / ex.CONFIG_FILE).read_text())
cfg["experiment"]["seeds"], cfg["experiment"]["seed"] = 2, 5
mngr = ex._manager(dst / "checkpoints", 3)
ex.write_json(dst / "checkpoints" / ex.CONFIG_FILE, cfg)
ex._save(mngr, step, two, {"rows": [], "timing": {}})
mngr.wait_until_finished()
mngr.close()
"""


def test_load_policy_of_a_run_split_over_devices(run, tmp_path):
    """A 2-seed checkpoint saved over 2 devices (as a sharded run saves it) loads on one
    device, each seed its own (seed 6's arrays are twice seed 5's here)."""
    out, _ = run
    env = {**os.environ, "XLA_FLAGS": xla_flags_with_devices(2), "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", _SHARDED_COPY, str(out), str(tmp_path / "two"),
                           str(ITERATIONS)], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    one = load_policy(out)
    a, b = load_policy(tmp_path / "two", seed=5), load_policy(tmp_path / "two", seed=6)
    np.testing.assert_array_equal(a.params.x_std, one.params.x_std)
    np.testing.assert_array_equal(b.params.x_std, 2 * np.asarray(one.params.x_std))
    with pytest.raises(ValueError, match="seed=0: .* has seeds 5 .. 6"):
        load_policy(tmp_path / "two")


# ----------------------------------------------------------------------------- NumPy export


def _random_params(rng, dx: int, hidden_bias: bool):
    X, U = rng.normal(size=(50, dx)) * rng.uniform(0.1, 100, dx), rng.normal(size=(50, 1))
    p = init_policy(jax.random.PRNGKey(int(rng.integers(1 << 30))), jnp.asarray(X), jnp.asarray(U),
                    hidden_bias=hidden_bias)
    # weights of order one, so that about half the hidden units are off on any input
    net = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)), p.net)
    return p.replace(net=net), X


@pytest.mark.parametrize("hidden_bias", [True, False])
def test_numpy_forward_equals_policy_apply(hidden_bias):
    rng = np.random.default_rng(11)
    p, X = _random_params(rng, 8, hidden_bias)
    policy = TrainedPolicy(params=p, history=2, iteration=0, seed=0, rig_cfg=RIG, task_cfg=TASK, config={})
    w = policy.weights()
    assert ("hidden_bias" in w) == hidden_bias
    x = np.concatenate([X + rng.normal(size=X.shape) * 3 * X.std(0), rng.normal(size=(200, 8)) * 1e3])
    want = np.asarray(policy_apply(p, jnp.asarray(x)))
    got = numpy_policy.forward(w, x)
    assert got.shape == want.shape == (len(x), 1)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * max(1.0, np.abs(want).max()))
    np.testing.assert_allclose(numpy_policy.forward(w, x[0]), want[0], rtol=0, atol=1e-12)
    hidden = (x - w["x_mean"]) / w["x_std"] @ w["hidden_kernel"] + w.get("hidden_bias", 0.0)
    assert 0.2 < np.mean(hidden > 0) < 0.8  # the gates are mixed: the relu is exercised


def test_npz_export_runs_without_jax(recorded, tmp_path):
    """export_npz + numpy_policy, loaded by path in a Python without JAX, act as the policy."""
    policy, _, r = recorded
    path = policy.export_npz(tmp_path / "policy.npz")
    S, U = r.S[0, 0, 1], r.U[0, 0, 1]
    np.save(tmp_path / "S.npy", S)
    code = f"""
import importlib.util, json, sys
import numpy as np
spec = importlib.util.spec_from_file_location("numpy_policy", {str(REPO / 'gpsjax/policy/numpy_policy.py')!r})
m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m)
p = m.NumpyPolicy.load({str(path)!r})
S = np.load({str(tmp_path / 'S.npy')!r})
u = np.stack([p.act(s) for s in S[:-1]])
np.save({str(tmp_path / 'U.npy')!r}, u)
assert "jax" not in sys.modules and "gpsjax" not in sys.modules, sorted(sys.modules)
print(json.dumps({{"n": p.n, "max_velocity": p.max_velocity, "iteration": p.config["checkpoint"]["iteration"]}}))
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    meta = json.loads(proc.stdout)
    assert meta == {"n": policy.history, "max_velocity": RIG.max_velocity, "iteration": policy.iteration}
    np.testing.assert_allclose(np.load(tmp_path / "U.npy"), U, rtol=0, atol=1e-12)
    with np.load(path) as f:
        assert int(f["format_version"]) == numpy_policy.FORMAT_VERSION
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a gpsjax policy export"):
        numpy_policy.NumpyPolicy.load(tmp_path / "other.npz")


# ----------------------------------------------------------------------------- evaluate.py


@pytest.fixture(scope="module")
def evaluated(run, recorded, tmp_path_factory):
    """evaluate.py on the run, with the fills of `recorded` (the same program's shape)."""
    out, _ = run
    _, fills, _ = recorded
    dest = tmp_path_factory.mktemp("evaluation")
    args = [str(out), "--draws", str(DRAWS), "--fills", ",".join(repr(float(f)) for f in fills),
            "--animate", "--render", "draw", "--out", str(dest)]
    res = runner.invoke(experiment_script("evaluate").app, args)
    assert res.exit_code == 0, res.output
    return res.output, dest, fills


def test_evaluate_prints_the_table_and_writes_json(evaluated, recorded):
    output, dest, fills = evaluated
    assert "| controller | mean abs error (g) | 90th percentile (g) | max abs error (g) | within ±10 g |" in output
    data = json.loads((dest / "evaluation.json").read_text())
    assert list(data["controllers"]) == ["GPS policy", "PID", "OnsetPour"]
    assert data["draws"] == DRAWS and data["fills_g"] == list(fills) and data["iteration"] == ITERATIONS
    assert data["changed_from_training"] == [] and data["rig"] == ex.config_to_json(RIG)
    for name, c in data["controllers"].items():
        e = np.asarray(c["errors_g"])
        assert e.shape == (DRAWS, len(fills))
        a = np.abs(e)
        row = (f"| {name} | {a.mean():.1f} | {np.percentile(a, 90):.1f} | {a.max():.1f} | "
               f"{100 * np.mean(a <= 10):.0f} % |")
        assert row in output, (row, output)
        assert c["p90_abs_error_g"] == pytest.approx(np.percentile(a, 90), rel=1e-12)
        assert c["within_tolerance"] == np.mean(a <= 10)
        assert [f["mean_abs_error_g"] for f in c["per_fill"]] == pytest.approx(a.mean(axis=0), rel=1e-12)
    # draw 1 of the policy: the keys PRNGKey(0 + 1) split over the fills, a fresh rollout
    assert not np.allclose(data["controllers"]["GPS policy"]["errors_g"][0],
                           data["controllers"]["GPS policy"]["errors_g"][1])
    assert (dest / "error_distribution.png").read_bytes()[:4] == b"\x89PNG"


def test_evaluate_writes_the_animation_with_a_frame_per_step(evaluated):
    _, dest, _ = evaluated
    with Image.open(dest / "pour.gif") as im:
        assert im.n_frames == TASK.horizon + 1
        w, h = im.size
        assert w > 600 and h > 400  # three columns


def test_evaluate_on_another_rig_and_bad_values(run, tmp_path):
    out, _ = run
    app = experiment_script("evaluate").app
    bad = [
        ([str(tmp_path / "nope")], ["RUN_DIR", "no run at"]),
        ([str(tmp_path)], ["RUN_DIR", "not a run directory"]),
        ([str(out), "--seed", "3"], ["--seed", "seed=3"]),
        ([str(out), "--step", "9"], ["--step", "step=9"]),
        ([str(out), "--draws", "0"], ["--draws"]),
        ([str(out), "--fills", "250,abc"], ["--fills", "abc"]),
        ([str(out), "--fills", "50,300"], ["--fills", "target"]),
        ([str(out), "--fills", "300,900"], ["--fills", "capacity"]),
        ([str(out), "--cup-radius", "-1"], ["--cup-radius", "-1"]),
        ([str(out), "--target", "250"], ["--target", "250"]),
        ([str(out), "--set", "task.history=3"], ["history=3", "n=2"]),
        ([str(out), "--set", "gps.lam=1"], ["--set", "rig. and task."]),
        ([str(out), "--render", "nope"], ["--render", "nope"]),
    ]
    for args, words in bad:
        res = runner.invoke(app, [*args, "--out", str(tmp_path / "ev")], env={"COLUMNS": "200"})
        assert res.exit_code != 0, (args, res.output)
        for w in words:
            assert w in res.output, (args, w, res.output)
    assert not (tmp_path / "ev").exists()  # nothing written on a bad value


# ----------------------------------------------------------------------------- the animation


def _fake_rollouts(F: int, T: int):
    rng = np.random.default_rng(5)
    angle = np.linspace(0.0, 1.8, T + 1)[None].repeat(F, 0)
    cup = np.linspace(300.0, 180.0, T + 1)[None].repeat(F, 0)
    S = rng.normal(size=(F, T + 1, 4))
    return {"S": S, "U": rng.uniform(-1, 1, (F, T, 1)), "poured": 300.0 - cup, "angle": angle, "cup_g": cup}


def test_animation_frames_and_the_drawn_cup(tmp_path):
    T = 6
    r = _fake_rollouts(2, T)
    path = animation.animate_pours(r, [250.0, 350.0], tmp_path / "a.gif", RIG, TASK)
    with Image.open(path) as im:
        assert im.n_frames == T + 1
    frames = np.zeros((2, T + 1, 30, 40, 3), np.uint8)
    frames[..., 0] = np.arange(T + 1)[None, :, None, None] * 30  # a different picture per frame
    path = animation.animate_pours(r, [250.0, 350.0], tmp_path / "b.gif", RIG, TASK, frames=frames)
    with Image.open(path) as im:
        assert im.n_frames == T + 1
    with pytest.raises(ValueError, match="frames"):
        animation.animate_pours(r, [250.0, 350.0], tmp_path / "c.gif", RIG, TASK, frames=frames[:, :2])
    with pytest.raises(ValueError, match=".gif or .mp4"):
        animation.animate_pours(r, [250.0, 350.0], tmp_path / "c.png", RIG, TASK)
    with pytest.raises(ValueError, match="render='x'"):
        animation.cup_frames(RIG, r["angle"], "x")
    # the section's geometry: hinge at mid-height, area = 2 R H, the water's share of it
    R, H = RIG.cup_radius_cm, RIG.cup_height_cm
    cup = animation.cup_section(0.7, R, H)
    np.testing.assert_allclose(cup.mean(axis=0), 0.0, atol=1e-12)
    assert animation.polygon_area(cup) == pytest.approx(2 * R * H)
    cap = np.pi * R**2 * H
    for angle, grams in ((0.0, 150.0), (0.5, 200.0), (1.0, 60.0)):
        water = animation.water_section(angle, grams, R, H)
        assert animation.polygon_area(water) == pytest.approx(grams / cap * 2 * R * H, rel=1e-9)
        assert np.ptp(water[np.isclose(water[:, 1], water[:, 1].max()), 1]) < 1e-9  # a level surface
    lip = animation.cup_section(1.0, R, H)[2]  # the lower lip corner, tilted to +x
    full = animation.water_section(1.0, 0.9 * cap, R, H)
    assert full[:, 1].max() == pytest.approx(lip[1], abs=1e-9)  # never above the lip
    assert len(animation.water_section(np.pi, 300.0, R, H)) == 0  # upside down: empty


def test_animate_run_from_the_run_dir(run, tmp_path):
    out, _ = run
    path, note = animation.animate_run(out, path=tmp_path / "pour.gif", render="draw")
    assert note == "cup drawn (render='draw')"
    with Image.open(path) as im:
        assert im.n_frames == TASK.horizon + 1


def test_pour_cli_animates_at_the_end(run, tmp_path, monkeypatch):
    """--animate on the experiment's command line calls animation.animate_run on its out dir
    (stubbed here: test_animate_run_from_the_run_dir runs the real one); off by default."""
    from test_experiment import TINY_ARGS

    calls = []
    monkeypatch.setattr(animation, "animate_run",
                        lambda out, seed: calls.append((out, seed)) or (out / "pour.gif", "stub"))
    base = [*TINY_ARGS, "--iterations", "1", "--eval-fills", "0", "--no-figures"]
    res = runner.invoke(ex.app, [*base, "--out", str(tmp_path / "a"), "--animate"])
    assert res.exit_code == 0, res.output
    assert calls == [(tmp_path / "a", 0)] and "pour.gif" in res.output
    res = runner.invoke(ex.app, [*base, "--out", str(tmp_path / "b")])
    assert res.exit_code == 0, res.output
    assert len(calls) == 1


def test_diagnose_forecast_and_bias_spread_by_hand():
    """experiments/diagnose.py: the open-loop forecast against a NumPy loop on a random model,
    its final-r error and spectral radius, and bias / spread of a hand-made error table."""
    from gpsjax.dynamics import LinearGaussianDynamics

    d = experiment_script("diagnose")
    rng = np.random.default_rng(3)
    T, dx, du, R = 5, 4, 1, 3
    F = rng.normal(scale=0.4, size=(T, dx, dx + du))
    f = rng.normal(size=(T, dx))
    dyn = LinearGaussianDynamics(F=jnp.asarray(F), f=jnp.asarray(f), Sigma=jnp.zeros((T, dx, dx)),
                                 x0_mean=jnp.zeros(dx), x0_cov=jnp.eye(dx))
    X = rng.normal(size=(R, T + 1, dx))
    U = rng.normal(size=(R, T, du))
    want = []
    for r in range(R):
        x = X[r, 0]
        for t in range(T):
            x = F[t] @ np.concatenate([x, U[r, t]]) + f[t]
        want.append(x)
    want = np.array(want)
    got = np.asarray(d.open_loop_forecast(dyn, jnp.asarray(X[0, 0]), jnp.asarray(U[0])))
    np.testing.assert_allclose(got[-1], want[0], rtol=1e-12)
    rho, err, err_mean = np.asarray(d.forecast_stats(dyn, jnp.asarray(X), jnp.asarray(U)))
    resid = want[:, 1] - X[:, -1, 1]
    assert err == pytest.approx(np.abs(resid).mean(), rel=1e-12)
    assert err_mean == pytest.approx(abs(resid.mean()), rel=1e-12)
    assert rho == pytest.approx(max(np.abs(np.linalg.eigvals(F[t, :, :dx])).max() for t in range(T)), rel=1e-9)
    e = np.array([[1.0, 3.0], [-4.0, -4.0]])  # condition 0: bias 2, sd 1; condition 1: bias 4, sd 0
    bias, spread = d.bias_spread(e)
    assert bias == pytest.approx(3.0) and spread == pytest.approx(np.sqrt(0.5))
    # the plan's response: rows (e_nom, e_plan, p_nom, p_plan); actual change = 3 x predicted - 1
    pred = rng.normal(size=7)
    rows = np.stack([np.full(7, 2.0), 2.0 + 3.0 * pred - 1.0, np.full(7, -5.0), -5.0 + pred], -1)
    corr, slope = d.response_stats(rows)
    assert corr == pytest.approx(1.0) and slope == pytest.approx(3.0)
    rows[:, 1] = 2.0 - pred  # the opposite way
    assert d.response_stats(rows) == pytest.approx((-1.0, -1.0))


def test_diagnose_per_t_rows_by_hand_and_bad_seeds():
    """--same-delay --per-t: the per-timestep table of hand-made arrays, and a bad seed list
    named."""
    import typer

    d = experiment_script("diagnose")
    rng = np.random.default_rng(5)
    N, R, T, fit = 2, 4, 3, 2
    err = rng.normal(size=(N, R, T))
    P = np.cumsum(rng.uniform(size=(N, R, T + 1)), axis=2)
    A = rng.uniform(size=(N, R, T + 1))
    sd = rng.uniform(size=(N, T))
    rows = d.per_t_rows(fit, err, P, A, sd)
    t = 1
    flow = P[:, :, t + 1] - P[:, :, t]
    want = [np.sqrt(np.mean(err[:, fit:, t] ** 2)), np.sqrt(np.mean(err[:, :fit, t] ** 2)),
            np.sqrt(np.mean(sd[:, t] ** 2)), flow.mean(), np.mean([flow[c].std() for c in range(N)]),
            A[:, :, t].mean()]
    np.testing.assert_allclose(rows[t], want, rtol=1e-12)
    assert d.per_t_seeds("0,3") == [0, 3] and d.per_t_seeds(None) is None
    for bad in ("a", "1,-2", ","):
        with pytest.raises(typer.BadParameter, match=re.escape(repr(bad))):
            d.per_t_seeds(bad)


def test_diagnose_reach_by_hand(run):
    """--reach: plan_reach's z against NumPy on random rollouts and a plan (a column without
    spread divides by the 1e-3 floor: 0 where the plan is on it, as every angle at t = 0),
    reach_row's summary of hand-made z, and the table's row for the tiny run's checkpoint
    against NumPy on the restored arrays."""
    d = experiment_script("diagnose")
    rng = np.random.default_rng(11)
    R, T, dx = 5, 4, 3
    X, U = rng.normal(size=(R, T + 1, dx)), rng.normal(size=(R, T, 1))
    Xp, Up = rng.normal(size=(T + 1, dx)), rng.normal(size=(T, 1))
    U[:, 0, 0] = 0.5  # no spread at t = 0
    Up[1, 0] = U[:, 1, 0].mean()  # on the mean at t = 1
    zu, za, du = (np.asarray(a) for a in d.plan_reach(*(jnp.asarray(a) for a in (X, U, Xp, Up))))
    np.testing.assert_allclose(zu[2:], np.abs(Up[2:, 0] - U[:, 2:, 0].mean(0)) / U[:, 2:, 0].std(0), rtol=1e-12)
    np.testing.assert_allclose(za, np.abs(Xp[:, 0] - X[..., 0].mean(0)) / X[..., 0].std(0), rtol=1e-12)
    np.testing.assert_allclose(du, np.abs(Up[:, 0] - U[..., 0].mean(0)), rtol=1e-12, atol=1e-12)
    assert zu[1] == pytest.approx(0.0, abs=1e-12) and zu[0] == pytest.approx(abs(Up[0, 0] - 0.5) / 1e-3)
    z = np.array([[0.5, 4.0], [2.0, 3.5]])
    assert d.reach_row(z, 2 * z, z, z) == pytest.approx([2.75, 4.0, 5.5, 8.0, 2.75, 2.75, 0.75])

    out = run[0]
    res = runner.invoke(d.app, [str(out), "--reach"])
    assert res.exit_code == 0, res.output
    row = next(line for line in res.output.splitlines() if line.startswith("| 0 |"))
    _, _, gps_cfg, st, _ = d.load(out, None)
    st = jax.tree.map(lambda a: np.asarray(a[0]), st)
    new, R = 1 + gps_cfg.samples_per_iteration, gps_cfg.fit_recent
    M = st.valid.shape[1]
    want = []
    for c in range(st.X.shape[0]):  # the R rollouts written before the newest `new`, by hand
        slots = [(st.count[c] - 1 - new - j) % M for j in range(R)][::-1]
        Xc, Uc = st.X[c, slots], st.U[c, slots]
        want.append([np.abs(p - a.mean(0)) / np.maximum(a.std(0), 1e-3) for a, p in
                     ((Uc[..., 0], st.nominal.U[c, :, 0]), (Uc[..., 0], st.trajectory.U[c, :, 0]),
                      (Xc[..., 0], st.trajectory.X[c, :, 0]))]
                    + [np.abs(st.trajectory.U[c, :, 0] - Uc[..., 0].mean(0))])
    zn, zu, za, du = (np.stack([w[i] for w in want]) for i in range(4))
    vals = d.reach_row(zn, zu, za, du)
    cells = [c.strip() for c in row.strip("|").split("|")][1:]
    assert [float(c) for c in cells[:-1]] == pytest.approx(vals[:-1], abs=0.006)
    assert cells[-1] == f"{vals[-1]:.0%}"


def test_diagnose_sensitivity_by_hand(monkeypatch):
    """--sensitivity: control_sensitivity's rig side is the central difference of the playback
    (here a known quadratic in U: exact), of the true error and of the last reading's, and its
    model side the gradient of the linear forecast (against the product of F's by hand);
    sensitivity_row's numbers against NumPy."""
    from gpsjax.control.controller import Trajectory
    from gpsjax.dynamics import LinearGaussianDynamics

    d = experiment_script("diagnose")
    rng = np.random.default_rng(13)
    T, dx, du = 6, 3, 1
    F = rng.normal(scale=0.5, size=(T, dx, dx + du))
    dyn = LinearGaussianDynamics(F=jnp.asarray(F), f=jnp.asarray(rng.normal(size=(T, dx))),
                                 Sigma=jnp.zeros((T, dx, dx)), x0_mean=jnp.zeros(dx), x0_cov=jnp.eye(dx))
    nominal = Trajectory(X=jnp.asarray(rng.normal(size=(T + 1, dx))), U=jnp.asarray(rng.normal(size=(T, du))))
    w, c = rng.normal(size=T), rng.normal(size=T)
    fake = lambda U: type("R", (), {"error": jnp.sum(w * U[:, 0] ** 2), "S": jnp.zeros((T + 1, 4)).at[-1, 1].set(
        -jnp.sum(c * U[:, 0]))})()
    monkeypatch.setattr(d, "playback", lambda rig, n, U, fill, key: fake(U))
    g_true, g_read, g_model = (np.asarray(a) for a in d.control_sensitivity(None, 1, dyn, nominal, 0.0, None, 0.1))
    np.testing.assert_allclose(g_true, 2 * w * np.asarray(nominal.U[:, 0]), rtol=1e-9)
    np.testing.assert_allclose(g_read, c, rtol=1e-9)
    want = []
    for t in range(T):  # d(-r_T)/d(u_t) = -[A_{T-1} ... A_{t+1} B_t]_r, A = F_x, B = F_u
        v = F[t][:, dx:]
        for s in range(t + 1, T):
            v = F[s][:, :dx] @ v
        want.append(-v[1, 0])
    np.testing.assert_allclose(g_model, want, rtol=1e-9)
    a = np.array([[1.0, -2.0, 0.05], [0.5, 0.0, 3.0]])
    b = np.array([[2.0, 1.0, -1.0], [1.0, 0.3, 2.0]])
    row = d.sensitivity_row(a, b)
    want = [np.corrcoef(a.ravel(), b.ravel())[0, 1], (a * b).sum() / (a * a).sum(), np.linalg.norm(b) / np.linalg.norm(a),
            3 / 4]  # the steps that matter: all but 0.05 and 0.0; the sign of -2 against 1 disagrees
    assert row == pytest.approx(want, rel=1e-12)


def test_diagnose_refit_options_go_together(tmp_path):
    """--open-loop, --replan and --fit-rollouts are refused, by name, without the options they
    go with, before anything is restored."""
    d = experiment_script("diagnose")
    for args, named in ((["--open-loop"], "--open-loop"), (["--fit-rollouts", "5"], "--fit-rollouts"),
                        (["--replan"], "--fit-rollouts"), (["--sensitivity", "0.05", "--open-loop"], "--open-loop")):
        res = runner.invoke(d.app, [str(tmp_path / "none"), *args])
        assert res.exit_code == 2 and named in res.output, (args, res.output)


def test_diagnose_names_a_bad_refit_or_probe_before_restoring_the_run(tmp_path):
    """--refit and --probe check their values against the run's own configs (its config file)
    before the checkpoint is restored: a typo is what is reported, not a restore error."""
    from gpsjax.experiment.configs import experiment_config

    d = experiment_script("diagnose")
    rig, task, gps_cfg = nbu.gps_configs(small=True)
    run = tmp_path / "run"  # a config and no checkpoint: restoring it would fail
    (run / "checkpoints").mkdir(parents=True)
    cfg = experiment_config(rig, task, gps_cfg, iterations=1, seeds=1, seed=0, eval_fills=0)
    (run / "checkpoints" / ex.CONFIG_FILE).write_text(json.dumps(cfg))
    for args, named in ((["--probe", "gps.fit_recnt=5"], "fit_recnt"),
                        (["--refit", "gps.fit_recent=5,x"], "gps.fit_recent=x"),
                        (["--probe", "fit_recent=5"], "expected gps.FIELD=V1,V2"),
                        (["--probe", f"gps.policy_rollouts={gps_cfg.initial_rollouts + 2}"], "policy_rollouts")):
        res = runner.invoke(d.app, [str(run), *args])
        assert res.exit_code == 2 and named in res.output and args[0] in res.output, res.output
    # an eta below eta_min is named; above eta_max it is the iteration's weight, eta_max raised
    res = runner.invoke(d.app, [str(run), "--probe", f"gps.eta={gps_cfg.eta_min / 2}"])
    assert res.exit_code == 2 and f"gps.eta={gps_cfg.eta_min / 2}" in res.output and "must lie in" in res.output, \
        res.output
    assert d.overrides_for("gps.eta", "1e6", gps_cfg) == ["gps.eta=1e6", "gps.eta_max=1000000.0"]
    assert d.overrides_for("gps.eta", str(gps_cfg.eta_max), gps_cfg) == [f"gps.eta={gps_cfg.eta_max}"]
    assert d.overrides_for("gps.lam", "1e6", gps_cfg) == ["gps.lam=1e6"]
    for valid in ("gps.fit_recent=2,3", f"gps.eta={gps_cfg.eta_max * 1e3},{gps_cfg.eta_min}"):
        res = runner.invoke(d.app, [str(run), "--probe", valid])  # valid: then the restore
        assert isinstance(res.exception, FileNotFoundError) and "no checkpoint" in str(res.exception)
    res = runner.invoke(d.app, [str(run), "--step", "3"])
    assert isinstance(res.exception, FileNotFoundError) and "no checkpoint 3" in str(res.exception)


def test_first_iteration_rows_by_hand():
    """experiments/first_iteration.py: per seed, each diagnostic's largest |value| over the
    conditions (a [K] one as it is), then kept as 0/1."""
    fi = experiment_script("first_iteration")
    m = {c: np.array([[1.0, -5.0, 2.0], [0.5, 3.0, -4.0]]) * (i + 1) for i, c in enumerate(fi.COLUMNS)}
    m["policy_loss"] = np.array([7.0, 1e16])
    m["accepted"] = np.array([True, False])
    rows = fi.seed_rows(m)
    want = [[5.0 * (i + 1) for i in range(len(fi.COLUMNS))], [4.0 * (i + 1) for i in range(len(fi.COLUMNS))]]
    want[0][fi.COLUMNS.index("policy_loss")], want[1][fi.COLUMNS.index("policy_loss")] = 7.0, 1e16
    np.testing.assert_array_equal(rows, np.c_[np.array(want), [1.0, 0.0]])


def test_first_iteration_condition_rows_by_hand():
    """experiments/first_iteration.py --per-condition: each diagnostic per seed and condition
    as it is (signed; a [K] one repeated over the conditions), then kept as 0/1."""
    fi = experiment_script("first_iteration")
    m = {c: np.array([[1.0, -5.0, 2.0], [0.5, 3.0, -4.0]]) * (i + 1) for i, c in enumerate(fi.COLUMNS)}
    m["policy_loss"] = np.array([7.0, 1e16])
    m["accepted"] = np.array([True, False])
    rows = fi.condition_rows(m)
    assert rows.shape == (2, 3, len(fi.COLUMNS) + 1)
    for k in range(2):
        for c in range(3):
            want = [m[col][k] if col == "policy_loss" else m[col][k, c] for col in fi.COLUMNS]
            np.testing.assert_array_equal(rows[k, c], want + [1.0 - k])


def test_first_iteration_model_rows_against_closed_forms():
    """experiments/first_iteration.py --model: a constant diagonal Fx grows as its largest entry
    to the power T; gains K = 0 leave the closed loop the open one; gains that cancel Fx
    (Fu K = -Fx) make the closed loop's product zero; and the maxima of |K| and |Fu|."""
    fi = experiment_script("first_iteration")
    T, dx = 5, 3
    rng = np.random.default_rng(8)
    a = np.array([1.5, -0.5, 0.9])
    Fx = np.broadcast_to(np.diag(a), (T, dx, dx))
    Fu = rng.normal(size=(T, dx, 1))
    g, rho = fi.growth(Fx)
    assert g == pytest.approx(T * np.log10(1.5), rel=1e-12) and rho == pytest.approx(1.5, rel=1e-12)
    F = np.concatenate([Fx, Fu], -1)[None]  # one condition
    rows = fi.model_rows(F, np.zeros((1, T, 1, dx)))
    assert rows.shape == (1, len(fi.MODEL_COLUMNS))
    np.testing.assert_allclose(rows[0], [g, rho, g, 0.0, np.max(np.abs(Fu))], rtol=1e-12)
    Fu1 = np.broadcast_to(np.eye(dx), (T, dx, dx))  # du = dx: K = -Fx cancels it
    rows = fi.model_rows(np.concatenate([Fx, Fu1], -1)[None], -np.asarray(Fx)[None])
    assert rows[0, 2] < -100 and rows[0, 3] == pytest.approx(1.5) and rows[0, 4] == 1.0
    # the commands' R^2 on the states: 1 for u linear in x, about 0 for u independent of x,
    # only the valid rollouts counted (the invalid one holds commands unrelated to x)
    M, dx = 4, 3
    X = rng.normal(size=(2, M, T + 1, dx))
    U = np.stack([X[0, :, :-1] @ np.array([[1.0], [-2.0], [0.5]]) + 3.0, rng.normal(size=(M, T, 1))])
    U[0, 3] = rng.normal(size=(T, 1)) * 100
    valid = np.array([[True, True, True, False], [True] * M])
    r2 = fi.command_r2(X, U, valid)
    assert r2.shape == (2,) and r2[0] == pytest.approx(1.0, abs=1e-12) and r2[1] < 0.5


def test_fit_drift_is_zero_from_a_fresh_optimizer_and_not_with_momentum():
    """experiments/fit_drift.py: refitted onto its own commands, a policy's gradient is zero, so
    from a fresh Adam state it stays exactly where it is; with the momentum of an earlier fit
    left in the state it moves (what the script measures on a run)."""
    import dataclasses as dc

    from gpsjax.gps import GPSConfig
    from gpsjax.policy import PolicyFitConfig, init_opt_state, init_policy, regress_policy

    d = experiment_script("fit_drift")
    rng = np.random.default_rng(5)
    N, M, T, dx = 2, 3, 4, 8
    X = jnp.asarray(rng.normal(size=(N, M, T + 1, dx)))
    valid = jnp.asarray([[True, True, False], [True, False, True]])
    cfg = GPSConfig(inner_steps=2, policy_fit=PolicyFitConfig(num_steps=5, batch_size=None))
    params = init_policy(jax.random.PRNGKey(0), X[:, :, :-1].reshape(-1, dx), jnp.zeros((N * M * T, 1)))
    fresh = init_opt_state(params, cfg.policy_fit)
    r = np.asarray(d.drift(params, fresh, X, valid, jax.random.PRNGKey(1), cfg))
    assert r.shape == (2,) and np.all(r == 0.0)
    # an earlier fit onto other labels leaves momentum in the state
    x = X[:, :, :-1].reshape(-1, dx)
    _, moved, _ = regress_policy(params, fresh, x, jnp.asarray(rng.normal(size=(x.shape[0], 1))),
                                 jax.random.PRNGKey(2), dc.replace(cfg.policy_fit, num_steps=3))
    r = np.asarray(d.drift(params, moved, X, valid, jax.random.PRNGKey(1), cfg))
    assert np.all(r > 1e-4)

