"""Every seed of a run beside the baselines, on the same delay draws: the learning issue's bar.

    python experiments/evaluate_seeds.py runs/pour [--draws 16] [--new-fills 50] [--out DIR]

Each seed's final policy (gpsjax.load_policy), PID and the onset pour are rolled out in one
program on the run's training fills and on `--new-fills` fills drawn as pour.py's
--eval-fills (gpsjax.experiment.eval_fill_values), under the same `--draws` scale-delay draws
(gpsjax.evaluate.draw_keys(--key-seed, draws)), on the run's own rig. A seed meets the bar
on a set of fills when its mean |error| is below the onset pour's there, its 90th
percentile is at most --p90 g and every rollout is within the tolerance (10 g). Prints a
markdown table (one row per seed and set, and the mean with a 95 % interval over seeds) and
writes OUT/evaluation_seeds.json and .md (OUT defaults to RUN_DIR/evaluation).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer

import gpsjax  # noqa: F401  (float64)
from gpsjax.evaluate import baseline_controllers, compare_controllers
from gpsjax.experiment import TOLERANCE_G, eval_fill_values, mean_interval, write_json
from gpsjax.experiment.cli import script_start

app = typer.Typer(add_completion=False, rich_markup_mode=None)


def seed_rows(summary: dict, seeds: list[int], sets: dict, p90_bar: float, tol: float) -> list[dict]:
    """One row per (seed, set of fills): the policy's stats and the onset pour's mean there.
    summary: compare_controllers' (controllers "GPS seed s", "OnsetPour", "PID"); sets:
    {name: index array into the fills}."""
    rows = []
    for name, idx in sets.items():
        onset = np.abs(np.asarray(summary["controllers"]["OnsetPour"]["errors_g"]))[:, idx]
        pid = np.abs(np.asarray(summary["controllers"]["PID"]["errors_g"]))[:, idx]
        for s in seeds:
            a = np.abs(np.asarray(summary["controllers"][f"GPS seed {s}"]["errors_g"]))[:, idx]  # [D, F]
            row = {"seed": s, "fills": name, "mean_abs_error_g": float(a.mean()),
                   "p90_abs_error_g": float(np.percentile(a, 90)), "max_abs_error_g": float(a.max()),
                   "within_tolerance": float(np.mean(a <= tol)),
                   "onset_mean_abs_error_g": float(onset.mean()), "pid_mean_abs_error_g": float(pid.mean())}
            row["meets_bar"] = bool(row["mean_abs_error_g"] < row["onset_mean_abs_error_g"]
                                    and row["p90_abs_error_g"] <= p90_bar and row["max_abs_error_g"] <= tol)
            rows.append(row)
    return rows


def markdown(rows: list[dict], draws: int, p90_bar: float) -> str:
    lines = [f"| fills | seed | GPS mean \\|e\\| (g) | p90 (g) | max (g) | within ±10 g | onset pour mean (g) | "
             f"PID mean (g) | meets bar |", "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        lines.append(f"| {r['fills']} | {r['seed']} | {r['mean_abs_error_g']:.2f} | {r['p90_abs_error_g']:.2f} | "
                     f"{r['max_abs_error_g']:.1f} | {100 * r['within_tolerance']:.0f} % | "
                     f"{r['onset_mean_abs_error_g']:.2f} | {r['pid_mean_abs_error_g']:.1f} | "
                     f"{'yes' if r['meets_bar'] else 'no'} |")
    for name in dict.fromkeys(r["fills"] for r in rows):
        sub = [r for r in rows if r["fills"] == name]
        m, h = mean_interval([r["mean_abs_error_g"] for r in sub])
        p, ph = mean_interval([r["p90_abs_error_g"] for r in sub])
        w, _ = mean_interval([r["within_tolerance"] for r in sub])
        lines.append(f"| **{name}: mean over {len(sub)} seeds** | | **{m:.2f} ± {h:.2f}** | {p:.2f} ± {ph:.2f} | | "
                     f"{100 * w:.0f} % | {sub[0]['onset_mean_abs_error_g']:.2f} | {sub[0]['pid_mean_abs_error_g']:.1f} | "
                     f"{sum(r['meets_bar'] for r in sub)} of {len(sub)} |")
    lines.append(f"\n{draws} delay draws per fill; the bar: mean below the onset pour's, p90 <= {p90_bar:g} g, "
                 f"every rollout within ±10 g. Intervals: 95 % t intervals over seeds.")
    return "\n".join(lines)


@app.command()
def main(
    run_dir: Path = typer.Argument(..., metavar="RUN_DIR", help="A run's output directory (pour.py --out)."),
    draws: int = typer.Option(16, min=1, help="Delay draws per fill, the same for every controller."),
    new_fills: int = typer.Option(50, min=0, help="Fills beside the training ones (pour.py's --eval-fills draw)."),
    key_seed: int = typer.Option(1000, min=0, help="Seed of the delay draws (not the run's eval draws)."),
    step: Optional[int] = typer.Option(None, min=1, help="Checkpoint to load (default: the latest)."),
    p90: float = typer.Option(4.0, help="The bar's 90th percentile (g)."),
    out: Optional[Path] = typer.Option(None, help="Output directory (default: RUN_DIR/evaluation)."),
) -> None:
    """Evaluate every seed of RUN_DIR beside PID and the onset pour; print and write the table."""
    script_start()  # the collector and the compilation cache, as pour.py's
    from gpsjax.rig.rig import make_rig
    from gpsjax.trained import load_policy, run_config

    try:
        cfg = run_config(run_dir)
        first, count = int(cfg["experiment"]["seed"]), int(cfg["experiment"]["seeds"])
        seeds = list(range(first, first + count))
        policies = {f"GPS seed {s}": load_policy(run_dir, seed=s, step=step) for s in seeds}
    except (OSError, ValueError) as e:
        raise typer.BadParameter(str(e), param_hint="RUN_DIR") from None
    p0 = next(iter(policies.values()))
    rig_cfg, task_cfg = p0.rig_cfg, p0.task_cfg
    train = task_cfg.fills
    fills = np.concatenate([train, eval_fill_values(task_cfg, new_fills)]) if new_fills else train
    sets = {"training": np.arange(len(train))}
    if new_fills:
        sets["new"] = np.arange(len(train), len(fills))
    ctrls = {**policies, **baseline_controllers(rig_cfg, task_cfg)}
    summary, _ = compare_controllers(make_rig(rig_cfg, task_cfg), ctrls, fills, draws, key_seed, TOLERANCE_G)
    rows = seed_rows(summary, seeds, sets, p90, TOLERANCE_G)
    table = markdown(rows, draws, p90)
    typer.echo(f"{run_dir}: iteration {p0.iteration}, seeds {seeds[0]}..{seeds[-1]}\n\n{table}")
    out = Path(out) if out is not None else Path(run_dir) / "evaluation"
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "evaluation_seeds.json", {"run_dir": str(run_dir), "iteration": p0.iteration,
                                               "draws": draws, "key_seed": key_seed, "p90_bar_g": p90,
                                               "fills_g": fills.tolist(), "rows": rows})
    (out / "evaluation_seeds.md").write_text(table + "\n")


if __name__ == "__main__":
    app()
