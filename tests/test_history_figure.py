"""experiments/history_figure.py on hand-made results.json files: panels by scale window,
lines by n, the plotted means and intervals equal to hand-computed ones."""

import json
import math

import numpy as np
import pytest

from conftest import experiment_script


def _run(tmp_path, name, n, window, per_iteration, **rig):
    """A run dir with a results.json: per_iteration[i] = the K seeds' eval mean |error|."""
    d = tmp_path / name
    d.mkdir()
    res = {"config": {"rig": {"scale_window_min_s": window[0], "scale_window_max_s": window[1], **rig},
                      "gps": {"history": n}},
           "iterations": [{"iteration": i + 1, "eval": {"mean_abs_error_g": v}}
                          for i, v in enumerate(per_iteration)]}
    (d / "results.json").write_text(json.dumps(res))
    return d


def test_plotted_means_and_intervals(tmp_path):
    hf = experiment_script("history_figure")
    a4 = [[30.0, 20.0, 10.0], [6.0, 4.0, 2.0]]
    a1 = [[10.0, 12.0, 14.0], [3.0, None, 5.0]]  # a null (non-finite) seed is left out
    runs = [_run(tmp_path, "n4", 4, (0.5, 1.0), a4), _run(tmp_path, "n1", 1, (0.5, 1.0), a1),
            _run(tmp_path, "n2long", 2, (1.0, 2.0), [[8.0], [7.0]])]
    out = tmp_path / "fig.png"
    fig = hf.main([str(d) for d in runs] + ["--out", str(out)])
    assert out.is_file()
    short, long_ = fig.axes
    assert short.get_title() == "scale window 0.5-1 s" and long_.get_title() == "scale window 1-2 s"
    # lines in order of n: n = 1 first, then n = 4 (then the tolerance line)
    np.testing.assert_allclose(short.lines[0].get_ydata(), [12.0, 4.0])
    np.testing.assert_allclose(short.lines[1].get_ydata(), [20.0, 4.0])
    np.testing.assert_allclose(long_.lines[0].get_ydata(), [8.0, 7.0])
    m, h = hf.row_intervals(np.asarray(a4))
    np.testing.assert_allclose(h, [4.303 * 10.0 / math.sqrt(3), 4.303 * 2.0 / math.sqrt(3)])
    m, h = hf.row_intervals(np.asarray([[3.0, np.nan, 5.0]]))
    np.testing.assert_allclose([m[0], h[0]], [4.0, 12.706 * math.sqrt(2) / math.sqrt(2)])


def test_t_quantiles_and_the_interval_against_scipy():
    """gpsjax.experiment.t975 (tabled to df 30, Cornish-Fisher beyond) against scipy's t.ppf,
    and mean_interval against the t interval computed with it; None / NaN left out."""
    from scipy import stats

    from gpsjax.experiment import mean_interval, t975

    for df in [1, 2, 3, 5, 9, 17, 29, 30, 31, 45, 100, 1000]:
        assert t975(df) == pytest.approx(stats.t.ppf(0.975, df), abs=6e-4), df
    rng = np.random.default_rng(0)
    x = rng.normal(5.0, 2.0, size=10)
    m, h = mean_interval(list(x) + [None, float("nan")])
    want = stats.t.interval(0.95, 9, loc=x.mean(), scale=stats.sem(x))
    assert m == pytest.approx(x.mean()) and h == pytest.approx((want[1] - want[0]) / 2, rel=1e-4)
    assert mean_interval([3.0]) == (3.0, 0.0)
    with pytest.raises(ValueError, match="df=0"):
        t975(0)


def test_labelled_runs_on_two_rigs(tmp_path):
    """LABEL=RUN_DIR: lines by label in the order given, a panel per rig setting that differs
    (here the cup's radius), with its value in the title."""
    hf = experiment_script("history_figure")
    w = (0.5, 1.0)
    runs = [_run(tmp_path, "a", 4, w, [[9.0, 7.0]], cup_radius_cm=4.0),
            _run(tmp_path, "b", 4, w, [[5.0, 3.0]], cup_radius_cm=4.0),
            _run(tmp_path, "c", 4, w, [[2.0, 2.0]], cup_radius_cm=5.0)]
    fig = hf.main([f"zeta={runs[0]}", f"alpha={runs[1]}", f"zeta={runs[2]}", "--out", str(tmp_path / "f.png")])
    four, five = fig.axes
    assert four.get_title() == "scale window 0.5-1 s, cup_radius_cm 4.0"
    assert five.get_title() == "scale window 0.5-1 s, cup_radius_cm 5.0"
    assert [l.get_label() for l in four.lines[:2]] == ["zeta (2 seeds)", "alpha (2 seeds)"]
    np.testing.assert_allclose([four.lines[0].get_ydata()[0], four.lines[1].get_ydata()[0]], [8.0, 4.0])
    with pytest.raises(ValueError, match="two runs labelled 'zeta'"):
        hf.main([f"zeta={runs[0]}", f"zeta={runs[1]}", "--out", str(tmp_path / "g.png")])


def test_study_table_names_a_run_folder_without_results(tmp_path, monkeypatch, capsys):
    st = experiment_script("study_table")
    monkeypatch.setattr("sys.argv", ["study_table.py", f"a run={tmp_path / 'nothing'}"])
    with pytest.raises(SystemExit):
        st.main()
    assert "holds no results.json" in capsys.readouterr().err
