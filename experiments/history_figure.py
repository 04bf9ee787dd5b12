"""The history study's figure: mean |error| on the eval draws per iteration, one line per n.

    python experiments/history_figure.py RUN_DIR [RUN_DIR ...] [--out docs/figures/history_study.png] [--linear]

Each RUN_DIR holds a results.json of a multi-seed run (pour.py --seeds K --history n). The
runs are grouped into panels by their rig's scale window (rig.scale_window_min_s/max_s, the
sensor delay) and into lines by gps.history (n), both read from the run's config. A line is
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

from gpsjax.experiment import TOLERANCE_G, mean_interval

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


def group(runs: list[dict]) -> dict:
    """{(window min, max): {n: run}} sorted by window and n; run = {"results", "onset_g"}."""
    out: dict = {}
    for run in runs:
        key, n = delay_of(run["results"]), history_of(run["results"])
        if n in out.setdefault(key, {}):
            raise ValueError(f"two runs with n = {n} and scale window {key}")
        out[key][n] = run
    return {k: dict(sorted(out[k].items())) for k in sorted(out)}


def _panel(ax, window, lines: dict, log: bool) -> None:
    """One panel: the line and band of every n, the onset pour and the tolerance."""
    onset = []
    for j, (n, run) in enumerate(lines.items()):
        its, a = seed_curves(run["results"])
        m, h = row_intervals(a)
        ax.plot(its, m, color=f"C{j}", label=f"n = {n} ({a.shape[1]} seeds)")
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
    ax.set_title(f"scale window {window[0]:g}-{window[1]:g} s")
    ax.set_xlabel("iteration")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.legend(fontsize=7)


def plot_study(groups: dict, path=None, log: bool = True) -> Figure:
    """One panel per scale window (fig.axes in window order), one line per n (ax.lines[j] for
    the j-th smallest n): mean over seeds with the 95 % interval shaded."""
    fig = Figure(figsize=(5.2 * len(groups), 4.2))
    axes = fig.subplots(1, len(groups), sharey=True, squeeze=False)[0]
    for ax, (window, lines) in zip(axes, groups.items()):
        _panel(ax, window, lines, log)
    axes[0].set_ylabel("mean |error| on the eval draws (g)")
    fig.suptitle("History length n: the held policy per iteration, mean over seeds, 95 % interval")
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


def load_run(run_dir) -> dict:
    d = Path(run_dir)
    f = d / "results.json" if d.is_dir() else d
    return {"results": json.loads(f.read_text()), "onset_g": onset_mean(f.parent)}


def main(argv=None) -> Figure:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="RUN_DIR (or its results.json)")
    p.add_argument("--out", type=Path, default=Path("docs/figures/history_study.png"))
    p.add_argument("--linear", action="store_true", help="A linear y axis (default: log).")
    a = p.parse_args(argv)
    fig = plot_study(group([load_run(d) for d in a.runs]), a.out, log=not a.linear)
    print(f"wrote {a.out}")
    return fig


if __name__ == "__main__":
    main()
