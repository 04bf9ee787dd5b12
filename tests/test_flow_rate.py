"""gpsjax.evaluate.flow_stats (experiments/flow_rate.py's numbers) on hand-made pours: the
flow, the stop step, and the split of the error into per-fill bias and spread over draws;
experiments/flow_figure.py and experiments/baselines.py on top of them."""

import numpy as np
import pytest

from conftest import experiment_script
from gpsjax import evaluate as ev


def test_flow_stats_by_hand():
    dt = 0.5
    # D = 2 draws, N = 2 fills, T = 6 steps. Fill 0 pours 10 g a step over steps 1-3 (20 g/s)
    # on draw 0 and steps 2-4 on draw 1; fill 1 pours 1 g a step (2 g/s) over steps 0-4
    # on both draws.
    fast0 = np.cumsum([0, 0, 10, 10, 10, 0, 0])
    fast1 = np.cumsum([0, 0, 0, 10, 10, 10, 0])
    slow = np.cumsum([0, 1, 1, 1, 1, 1, 0])
    poured = np.array([[fast0, slow], [fast1, slow]], float)  # [D, N, T+1]
    error = np.array([[2.0, -1.0], [4.0, -3.0]])
    s = ev.flow_stats(poured, error, dt, end_steps=2)
    # stop steps: fill 0 at step 3 (draw 0) and 4 (draw 1); fill 1 at 4 on both
    assert s["stop_step"] == pytest.approx((3 + 4 + 4 + 4) / 4)
    assert s["stop_step_sd_over_draws"] == pytest.approx((0.5 + 0.0) / 2)
    assert s["peak_flow_g_per_s"] == pytest.approx((20 + 2 + 20 + 2) / 4)
    # the two steps up to the stop: 20 g/s both for the fast pours, 2 g/s for the slow
    assert s["end_flow_g_per_s"] == pytest.approx((20 + 2 + 20 + 2) / 4)
    assert s["mean_abs_error_g"] == pytest.approx(2.5)
    # per-fill means 3 and -2, per-fill standard deviations over the draws 1 and 1
    assert s["bias_rms_g"] == pytest.approx(np.sqrt((9 + 4) / 2))
    assert s["spread_rms_g"] == pytest.approx(1.0)
    # a rollout that never pours stops at step 0 and its end flow is its step 0's
    none = ev.flow_stats(np.zeros((1, 1, 7)), np.array([[-100.0]]), dt)
    assert none["stop_step"] == 0 and none["end_flow_g_per_s"] == 0 and none["peak_flow_g_per_s"] == 0


def test_markdown_has_a_row_per_controller():
    row = dict(mean_abs_error_g=1, bias_rms_g=1, spread_rms_g=1, peak_flow_g_per_s=1, end_flow_g_per_s=1,
               stop_step=1, stop_step_sd_over_draws=0)
    text = ev.flow_markdown({"GPS seed 0": row, "OnsetPour": row})
    assert text.count("\n") == 3 and "| OnsetPour |" in text


def test_flow_figure_plots_each_seed_and_the_onset_pour(tmp_path):
    import json

    import typer

    ff = experiment_script("flow_figure")
    row = lambda e, f: dict(mean_abs_error_g=e, end_flow_g_per_s=f)
    for name, seeds in (("a", 3), ("b", 2)):
        d = tmp_path / name / "evaluation"
        d.mkdir(parents=True)
        ctrls = {f"GPS seed {s}": row(1.0 + s, 10.0 * (s + 1)) for s in range(seeds)}
        ctrls["OnsetPour"] = row(2.0, 7.0)
        (d / "flow_rate.json").write_text(json.dumps({"controllers": ctrls}))
    runs = dict(ff.load(a) for a in (f"first={tmp_path / 'a'}", str(tmp_path / "b")))
    assert list(runs) == ["first", "b"]
    out = tmp_path / "fig" / "flow.png"
    fig = ff.plot_flow_error(runs, out)
    ax = fig.axes[0]
    # run a's seeds at (10, 1), (20, 2), (30, 3) and its onset pour at (7, 2); run b's 2 seeds
    np.testing.assert_allclose(ax.collections[0].get_offsets(), [[10, 1], [20, 2], [30, 3]])
    np.testing.assert_allclose(ax.collections[1].get_offsets(), [[7, 2]])
    assert len(ax.collections[2].get_offsets()) == 2
    assert out.is_file() and out.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(typer.BadParameter, match="flow_rate.py"):
        ff.load(str(tmp_path / "missing"))


def test_baselines_take_rig_and_task_overrides_and_refuse_bad_ones():
    bl = experiment_script("baselines")
    rig, task = bl.configs(["rig.cup_radius_cm=5", "task.pid_max_velocity=0.1", "task.target_g=50"])
    assert (rig.cup_radius_cm, task.pid_max_velocity, task.target_g) == (5.0, 0.1, 50.0)
    assert bl.configs([]) == (bl.RigConfig(), bl.TaskConfig())
    assert bl.configs(["gps.cost.flow=0"])[1].cost.flow == 0.0  # pour.py's old spelling of task.cost
    with pytest.raises(ValueError, match="gps.lam=1.*rig. and task."):
        bl.configs(["gps.lam=1"])
    with pytest.raises(ValueError, match="pid_max_velocity=-1"):
        bl.configs(["task.pid_max_velocity=-1"])
    with pytest.raises(ValueError, match="fill_max_g"):
        bl.configs(["rig.cup_radius_cm=2"])  # 400 g does not fit


def test_bias_spread_by_hand():
    """gpsjax.evaluate.bias_spread (error: [D, N]): a policy off by +2 g on one fill and -2 g on
    the other on every draw is all bias; one off by +-3 g by the draw, all spread."""
    r = ev.bias_spread(np.array([[2.0, -2.0]] * 4))
    assert (r["mean_abs_error_g"], r["bias_rms_g"], r["spread_rms_g"]) == (2.0, 2.0, 0.0)
    r = ev.bias_spread(np.array([[3.0, -3.0], [-3.0, 3.0]] * 2))
    assert (r["mean_abs_error_g"], r["bias_rms_g"], r["spread_rms_g"]) == (3.0, 0.0, 3.0)
    r = ev.bias_spread(np.array([[1.0, 0.0], [3.0, -4.0]]))  # fills' means 2 and -2, sds 1 and 2
    assert r["mean_abs_error_g"] == pytest.approx(2.0) and r["bias_rms_g"] == pytest.approx(2.0)
    assert r["spread_rms_g"] == pytest.approx(np.sqrt(2.5))


def test_draw_spread_reads_each_seed_of_a_run(tmp_path, capsys, monkeypatch):
    """experiments/draw_spread.py: one table row per seed, each bias_spread of that seed's
    eval_errors_g ([K, N, D], transposed to [D, N]) at the iteration asked."""
    import json

    rng = np.random.default_rng(0)
    ev_errors = rng.normal(size=(2, 3, 4))  # K = 2 seeds, N = 3 fills, D = 4 draws
    rows = [{"iteration": 1, "eval_errors_g": np.zeros((2, 3, 4)).tolist()},
            {"iteration": 2, "eval_errors_g": ev_errors.tolist()}]
    (tmp_path / "results.json").write_text(json.dumps({"iterations": rows}))
    d = experiment_script("draw_spread")
    monkeypatch.setattr("sys.argv", ["draw_spread.py", f"r={tmp_path}", "--at", "2"])
    d.main()
    lines = [l for l in capsys.readouterr().out.splitlines() if l.startswith("| r |")]
    assert len(lines) == 2
    for k, line in enumerate(lines):
        want = ev.bias_spread(ev_errors[k].T)
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[1:3] == ["2", str(k)]
        assert [float(c) for c in cells[3:]] == [round(want[f], 2) for f in
                                                 ("mean_abs_error_g", "bias_rms_g", "spread_rms_g")]
