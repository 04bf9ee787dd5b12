"""The paper's Figure 3 and the history ablation, from results dicts (gpsjax.experiment).

Every function takes the results dict (the content of results.json) and
returns a matplotlib ``Figure`` built without pyplot, so it neither needs a
display nor changes a notebook's backend; ``path`` saves it as a PNG
(atomically: a temporary file, then os.replace).

- :func:`plot_errors`: Figure 3(a), the signed error of every condition per
  iteration with the +-10 g band (with K seeds: the mean over seeds, and the
  min-max over seeds shaded);
- :func:`plot_mean_std`: Figure 3(b), the mean +- std of the errors per
  iteration (with K seeds: over seeds and conditions);
- :func:`plot_history_ablation`: mean |error| per iteration of several runs,
  labelled (e.g. n = 1 against n = 4), with the spread over seeds;
- :func:`plot_error_distribution`: an evaluation's (experiments/evaluate.py) errors per
  fill and controller over the delay draws.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Mapping

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from gpsjax.tasks.pouring import TOLERANCE_G


def _errors(results: dict):
    """(iterations: [I], errors: [I, K, N]) of a results dict."""
    its = np.asarray([r["iteration"] for r in results["iterations"]])
    e = np.asarray([r["errors_g"] for r in results["iterations"]], np.float64)
    if e.ndim == 2:
        e = e[:, None, :]
    return its, e


def save_figure(fig: Figure, path) -> None:
    """fig as a PNG at path, atomically (a temporary file renamed over it)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _band(ax, tol: float) -> None:
    ax.axhspan(-tol, tol, color="tab:green", alpha=0.12, lw=0, label=f"±{tol:g} g")
    ax.axhline(0.0, color="k", lw=0.6)


def plot_errors(results: dict, path=None, tolerance: float = TOLERANCE_G) -> Figure:
    """Figure 3(a): error (g, poured - target) of each condition per iteration.

    One line per condition, labelled by its fill: ax.lines[c] holds condition c's errors;
    with K seeds its mean over the seeds, and the min-max over the seeds is shaded.
    """
    its, e = _errors(results)
    K, N = e.shape[1], e.shape[2]
    fills = results.get("fills_g") or [None] * N
    fig = Figure(figsize=(7, 4.2))
    ax = fig.add_subplot()
    for c in range(N):
        label = f"{fills[c]:.0f} g" if fills[c] is not None else f"condition {c}"
        ax.plot(its, e[:, :, c].mean(axis=1), color=f"C{c % 10}", lw=1.2,
                marker="." if len(its) < 60 else None, label=label)
    if K > 1:
        for c in range(N):
            ax.fill_between(its, e[:, :, c].min(axis=1), e[:, :, c].max(axis=1), color=f"C{c % 10}",
                            alpha=0.15, lw=0)
    _band(ax, tolerance)
    ax.set_xlabel("iteration")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel("error (g)" if K == 1 else "error (g), mean and min-max over seeds")
    ax.set_title("Error of each condition" + (f" ({K} seeds)" if K > 1 else ""))
    if N <= 12:
        ax.legend(title="initial fill", fontsize=7, title_fontsize=7, ncol=2, loc="best")
    if path is not None:
        save_figure(fig, path)
    return fig


def mean_std(results: dict):
    """(iterations [I], mean [I], std [I]) of the errors over seeds and conditions."""
    its, e = _errors(results)
    flat = e.reshape(e.shape[0], -1)
    return its, flat.mean(axis=1), flat.std(axis=1)


def plot_mean_std(results: dict, path=None, tolerance: float = TOLERANCE_G) -> Figure:
    """Figure 3(b): mean +- std of the errors per iteration (over seeds and conditions).

    ax.lines[0] is the mean; ax.collections[-1] the +-std region.
    """
    its, m, s = mean_std(results)
    fig = Figure(figsize=(7, 4.2))
    ax = fig.add_subplot()
    ax.plot(its, m, color="tab:blue", marker="." if len(its) < 60 else None, label="mean")
    _band(ax, tolerance)
    ax.fill_between(its, m - s, m + s, color="tab:blue", alpha=0.25, lw=0, label="± std")
    K = _errors(results)[1].shape[1]
    ax.set_xlabel("iteration")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel("error (g)")
    ax.set_title("Mean and standard deviation of the error"
                 + (f" (over {K} seeds x conditions)" if K > 1 else ""))
    ax.legend(fontsize=8)
    if path is not None:
        save_figure(fig, path)
    return fig


def save_figure3(results: dict, out) -> list[Path]:
    """Write fig3a_errors.png and fig3b_mean_std.png into out -> their paths."""
    out = Path(out)
    paths = [out / "fig3a_errors.png", out / "fig3b_mean_std.png"]
    plot_errors(results, paths[0])
    plot_mean_std(results, paths[1])
    return paths


def mean_abs_per_seed(results: dict):
    """(iterations [I], mean |error| over conditions [I, K])."""
    its, e = _errors(results)
    return its, np.abs(e).mean(axis=2)


def plot_history_ablation(runs: Mapping[str, dict], path=None, log: bool = True,
                          tolerance: float = TOLERANCE_G) -> Figure:
    """Mean |error| per iteration for several runs, e.g. {"n = 1": r1, "n = 4": r4}.

    The line is the mean over seeds of the mean |error| over conditions (ax.lines[j]
    for the j-th run); with several seeds the min-max over seeds is shaded.
    """
    fig = Figure(figsize=(7, 4.2))
    ax = fig.add_subplot()
    for j, (label, res) in enumerate(runs.items()):
        its, a = mean_abs_per_seed(res)
        ax.plot(its, a.mean(axis=1), color=f"C{j}", label=label + (f" ({a.shape[1]} seeds)"
                                                                   if a.shape[1] > 1 else ""))
        if a.shape[1] > 1:
            ax.fill_between(its, a.min(axis=1), a.max(axis=1), color=f"C{j}", alpha=0.2, lw=0)
    ax.axhline(tolerance, color="tab:green", ls="--", lw=0.8, label=f"{tolerance:g} g")
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel("mean |error| (g)")
    ax.set_title("History length n")
    ax.legend(fontsize=8)
    if path is not None:
        save_figure(fig, path)
    return fig


def plot_error_distribution(evaluation: dict, path=None, tolerance: float = TOLERANCE_G) -> Figure:
    """The error distribution per fill of every controller of an evaluation (the JSON of
    experiments/evaluate.py: "fills_g": [N], "controllers": {name: {"errors_g": [D][N]}}).

    One box per controller and fill over the D delay draws, the draws as dots beside it;
    ax.collections[j] (after the band) holds controller j's dots.
    """
    fills = np.asarray(evaluation["fills_g"], np.float64)
    ctrls = evaluation["controllers"]
    N, C = len(fills), len(ctrls)
    fig = Figure(figsize=(max(7.0, 0.9 * N * C / 2 + 3), 4.2))
    ax = fig.add_subplot()
    _band(ax, tolerance)
    width = 0.8 / C
    for j, (name, c) in enumerate(ctrls.items()):
        e = np.asarray(c["errors_g"], np.float64).reshape(-1, N)  # [D, N]
        pos = np.arange(N) + (j - (C - 1) / 2) * width
        ax.boxplot(e, positions=pos, widths=0.8 * width, showfliers=False, manage_ticks=False,
                   patch_artist=True, boxprops={"facecolor": f"C{j}", "alpha": 0.35},
                   medianprops={"color": f"C{j}"})
        ax.scatter(np.broadcast_to(pos, e.shape).ravel(), e.ravel(), s=6, color=f"C{j}", alpha=0.7,
                   label=f"{name} (mean |e| {np.abs(e).mean():.1f} g)")
    ax.set_xticks(np.arange(N), [f"{f:.0f}" for f in fills], fontsize=8 if N <= 12 else 6)
    ax.set_xlabel("initial fill (g)")
    ax.set_ylabel("error (g), poured - target")
    D = np.asarray(next(iter(ctrls.values()))["errors_g"]).reshape(-1, N).shape[0]
    ax.set_title(f"Error per fill over {D} delay draw{'s' if D > 1 else ''}")
    ax.legend(fontsize=8, loc="best")
    if path is not None:
        save_figure(fig, path)
    return fig
