"""Learning curves over seeds: mean |error| on the eval draws per iteration, one line per run.

    python experiments/history_figure.py RUN_DIR [RUN_DIR ...] [--out docs/figures/history_study.png] [--linear]
    python experiments/history_figure.py LABEL=RUN_DIR [LABEL=RUN_DIR ...] --out FIG.png

Each RUN_DIR holds a results.json of a multi-seed run (pour.py --seeds K). The runs are
grouped into panels by their rig's scale window (rig.scale_window_min_s/max_s, the sensor
delay) and by any other rig or task field that differs between them, all read from the runs'
configs. A line is labelled LABEL, or without one by gps.history (n: the history study). A line is
the mean over seeds of the held policy's mean |error| on the run's fixed eval draws
(results.json iterations[i].eval.mean_abs_error_g, one value per seed); the band is its
95 % t interval over seeds (on the default log axis a lower bound <= 0 is drawn at
0.01 g). Where RUN_DIR/eval (or RUN_DIR/evaluation) holds
evaluate_seeds.py's evaluation_seeds.json, the onset pour's mean |error| on the training
fills there is drawn as a dotted line (other delay draws than the eval draws: a reference
level, not the same sample).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from gpsjax.experiment import TOLERANCE_G, mean_interval, upgrade_config

LOG_FLOOR_G = 0.01  # on the log axis a band's lower bound <= 0 is drawn at this value


def seed_curves(results: dict):
    """(iterations [I], mean |error| on the eval draws [I, K]) of a results dict; null -> NaN."""
    rows = [r for r in results["iterations"] if r.get("eval")]
    its = np.asarray([r["iteration"] for r in rows])
    a = np.asarray([[np.nan if v is None else v for v in r["eval"]["mean_abs_error_g"]] for r in rows],
                   np.float64)
    return its, a.reshape(len(rows), -1)


def row_intervals(a: np.ndarray):
    """Per row of a [I, K]: gpsjax.experiment.mean_interval over its entries -> (mean [I], half [I])."""
    m, h = np.asarray([mean_interval(row) for row in a]).T.reshape(2, -1)
    return m, h


def delay_of(results: dict) -> tuple[float, float]:
    rig = results["config"]["rig"]
    return float(rig["scale_window_min_s"]), float(rig["scale_window_max_s"])


def history_of(results: dict) -> int:
    return int(results["config"]["gps"]["history"])


def _setting(results: dict) -> dict:
    """The run's rig and task fields (dotted, JSON text) other than the scale window."""
    cfg = upgrade_config(results["config"])  # a field made after a run reads as what it ran with
    return {f"{part}.{k}": json.dumps(v, sort_keys=True) for part in ("rig", "task")
            for k, v in cfg.get(part, {}).items() if k not in ("scale_window_min_s", "scale_window_max_s")}


def group(runs: list[dict]) -> dict:
    """{panel title: {line label: run}}: a panel per scale window and per rig / task setting
    that differs between the runs, a line per run labelled by its LABEL= or else by n
    (sorted by n); run = {"results", "onset_g", "label"}."""
    settings = [_setting(r["results"]) for r in runs]
    varying = sorted({k for s in settings for k in s if any(s.get(k) != t.get(k) for t in settings)})
    out: dict = {}
    for run, setting in sorted(zip(runs, settings), key=lambda rs: delay_of(rs[0]["results"])):
        window = delay_of(run["results"])
        title = ", ".join([f"scale window {window[0]:g}-{window[1]:g} s"] +
                          [f"{k.split('.', 1)[1]} {setting.get(k)}" for k in varying])
        label = run.get("label") or f"n = {history_of(run['results'])}"
        if label in out.setdefault(title, {}):
            raise ValueError(f"two runs labelled {label!r} in the panel {title!r}")
        out[title][label] = run
    by_n = lambda item: ((1, 0) if item[1].get("label") else (0, history_of(item[1]["results"])))
    return {t: dict(sorted(lines.items(), key=by_n)) for t, lines in out.items()}


def _panel(ax, title: str, lines: dict, log: bool) -> None:
    """One panel: the line and band of every run, the onset pour and the tolerance."""
    onset = []
    for j, (label, run) in enumerate(lines.items()):
        its, a = seed_curves(run["results"])
        m, h = row_intervals(a)
        ax.plot(its, m, color=f"C{j}", label=f"{label} ({a.shape[1]} seeds)")
        lo = np.where(m - h > 0, m - h, LOG_FLOOR_G) if log else m - h
        ax.fill_between(its, lo, m + h, color=f"C{j}", alpha=0.2, lw=0)
        if run.get("onset_g") is not None:
            onset.append(run["onset_g"])
    if onset:
        ax.axhline(float(np.mean(onset)), color="k", ls=":", lw=1.0,
                   label=f"onset pour ({np.mean(onset):.1f} g, evaluate_seeds)")
    ax.axhline(TOLERANCE_G, color="tab:green", ls="--", lw=0.8, label=f"{TOLERANCE_G:g} g")
    if log:
        ax.set_yscale("log")
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("iteration")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.legend(fontsize=7)


def plot_study(groups: dict, path=None, log: bool = True) -> Figure:
    """One panel per group (fig.axes in group order), one line per run (ax.lines[j] for the
    j-th of the group): mean over seeds with the 95 % interval shaded."""
    fig = Figure(figsize=(5.2 * len(groups), 4.2))
    axes = fig.subplots(1, len(groups), sharey=True, squeeze=False)[0]
    for ax, (title, lines) in zip(axes, groups.items()):
        _panel(ax, title, lines, log)
    axes[0].set_ylabel("mean |error| on the eval draws (g)")
    fig.suptitle("The held policy per iteration on the eval draws: mean over seeds, 95 % interval")
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, format="png", dpi=120, bbox_inches="tight")
    return fig


def onset_mean(run_dir: Path):
    """The onset pour's mean |error| on the training fills from evaluate_seeds.py's output, or None."""
    for sub in ("eval", "evaluation"):
        f = run_dir / sub / "evaluation_seeds.json"
        if f.is_file():
            rows = [r for r in json.loads(f.read_text())["rows"] if r["fills"] == "training"]
            return float(rows[0]["onset_mean_abs_error_g"]) if rows else None
    return None


def load_run(arg: str) -> dict:
    """A run from RUN_DIR, its results.json, or LABEL=RUN_DIR."""
    label, _, path = arg.rpartition("=") if "=" in arg else (None, "", arg)
    d = Path(path)
    f = d / "results.json" if d.is_dir() else d
    return {"results": json.loads(f.read_text()), "onset_g": onset_mean(f.parent), "label": label or None}


def main(argv=None) -> Figure:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="RUN_DIR, its results.json, or LABEL=RUN_DIR")
    p.add_argument("--out", type=Path, default=Path("docs/figures/history_study.png"))
    p.add_argument("--linear", action="store_true", help="A linear y axis (default: log).")
    a = p.parse_args(argv)
    fig = plot_study(group([load_run(d) for d in a.runs]), a.out, log=not a.linear)
    print(f"wrote {a.out}")
    return fig


if __name__ == "__main__":
    main()
