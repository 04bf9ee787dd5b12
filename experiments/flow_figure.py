"""How fast a policy pours against how precise it is: one point per seed, one colour per run.

    python experiments/flow_figure.py LABEL=RUN_DIR [LABEL=RUN_DIR ...] [--out docs/figures/flow_vs_error.png]

Reads each RUN_DIR/evaluation/flow_rate.json (written by experiments/flow_rate.py) and draws,
per seed, its flow over the steps before the stop (g/s) against its mean |error| (g) on the
training fills under flow_rate's delay draws; the run's onset pour is a star of the same
colour. Both axes are logarithmic. The picture of RESULTS.md's flow section: the seeds that
pour slowly are the precise ones.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer
from matplotlib.figure import Figure
from matplotlib.ticker import FormatStrFormatter, LogLocator, NullFormatter

app = typer.Typer(add_completion=False, rich_markup_mode=None)
ONSET = "OnsetPour"


def load(arg: str) -> tuple[str, dict]:
    """LABEL=RUN_DIR (or RUN_DIR, labelled by its name) -> (label, flow_rate.json's controllers)."""
    label, _, path = arg.rpartition("=") if "=" in arg else ("", "", arg)
    f = Path(path) / "evaluation" / "flow_rate.json"
    if not f.is_file():
        raise typer.BadParameter(f"{arg!r}: no {f} (run experiments/flow_rate.py {path} first)")
    return label or Path(path).name, json.loads(f.read_text())["controllers"]


def plot_flow_error(runs: dict, path=None) -> Figure:
    """runs: {label: {controller name: flow_stats row}} -> the figure; ax.collections[2 j]
    holds run j's seeds and [2 j + 1] its onset pour (when it has one)."""
    fig = Figure(figsize=(6.4, 4.6))
    ax = fig.subplots()
    for j, (label, rows) in enumerate(runs.items()):
        seeds = [r for name, r in rows.items() if name != ONSET]
        ax.scatter([r["end_flow_g_per_s"] for r in seeds], [r["mean_abs_error_g"] for r in seeds],
                   color=f"C{j}", s=22, label=f"{label} ({len(seeds)} seeds)")
        if ONSET in rows:
            o = rows[ONSET]
            ax.scatter([o["end_flow_g_per_s"]], [o["mean_abs_error_g"]], color=f"C{j}", marker="*", s=180,
                       edgecolors="k", linewidths=0.8)
    ax.scatter([], [], color="w", marker="*", s=120, edgecolors="k", label="onset pour of the run's rig")
    ax.set_xscale("log")
    ax.set_yscale("log")
    for axis in (ax.xaxis, ax.yaxis):  # plain numbers at 1-2-5 steps, not powers of ten
        axis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        axis.set_major_formatter(FormatStrFormatter("%g"))
        axis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("flow over the 2 s before the flow stops (g/s)")
    ax.set_ylabel("mean |error| over the delay draws (g)")
    ax.set_title("Slow pours are the precise ones (experiments/flow_rate.py)", fontsize=10)
    ax.legend(fontsize=7)
    if path is not None:
        from gpsjax.plots import save_figure

        Path(path).parent.mkdir(parents=True, exist_ok=True)
        save_figure(fig, path)
    return fig


@app.command()
def main(runs: list[str] = typer.Argument(..., help="LABEL=RUN_DIR, each with evaluation/flow_rate.json."),
         out: Path = typer.Option(Path("docs/figures/flow_vs_error.png"), help="The PNG to write.")):
    plot_flow_error(dict(load(a) for a in runs), out)
    print(f"wrote {out}")


if __name__ == "__main__":
    app()
