"""Per-seed metrics of GPS's first iterations: what the inner loop did under the first fits.

    python experiments/first_iteration.py --seeds 10 --set gps.history=2 \
        --set rig.scale_window_min_s=1 --set rig.scale_window_max_s=2

Builds the programs of `pour.py --seeds K` for the default configs with the `--set`
overrides (pour.py's syntax: rig., task. or gps. fields), runs init and `--iterations`
iterations from `--seed`, and prints per iteration and seed the inner loop's diagnostics,
each the maximum over the conditions: iLQG's cost before the first and after the last
inner step (under the model), the step's KL, the predicted improvement, the policy fit's
loss, and whether the step was kept, without a run folder (a run's results.json has them
per seed in diagnostics_per_seed, but not the maximum over the conditions). A first fit that cannot identify the command shows as
costs and KLs many orders above the others.
"""

from __future__ import annotations

from typing import List

import jax
import numpy as np
import typer

import gpsjax  # noqa: F401  (float64)
from gpsjax import experiment as ex
from gpsjax.config import RigConfig, TaskConfig
from gpsjax.gps import GPSConfig

app = typer.Typer(add_completion=False)
COLUMNS = ("ilqg_cost_before", "ilqg_cost_after", "kl", "predicted_improvement", "policy_loss")


def seed_rows(metrics: dict) -> np.ndarray:
    """[K, len(COLUMNS) + 1] of one iteration's metrics (arrays [K, N] or [K]): each column's
    maximum over the conditions, then accepted as 0/1."""
    cols = [np.max(np.abs(np.asarray(metrics[c])).reshape(np.shape(metrics[c])[0], -1), axis=1)
            for c in COLUMNS]
    return np.stack(cols + [np.asarray(metrics["accepted"], np.float64)], axis=1)


def condition_rows(metrics: dict) -> np.ndarray:
    """[K, N, len(COLUMNS) + 1]: each column per seed and condition (a per-seed value, as the
    policy fit's loss, repeated over the conditions), then accepted as 0/1."""
    K, N = np.shape(metrics["ilqg_cost_before"])[:2]
    per = lambda a: np.broadcast_to(np.asarray(a, np.float64).reshape(K, -1), (K, N))
    return np.stack([per(metrics[c]) for c in COLUMNS] + [per(metrics["accepted"])], axis=2)


@app.command()
def main(seeds: int = typer.Option(10, min=1, help="Seeds, vmapped."),
         seed: int = typer.Option(0, min=0, help="First seed."),
         iterations: int = typer.Option(1, min=1, help="Iterations to run."),
         set_: List[str] = typer.Option([], "--set", help="SECTION.FIELD=VALUE, as pour.py's."),
         per_condition: bool = typer.Option(False, "--per-condition",
                                            help="A row per condition, not the maximum over them.")) -> None:
    rig_cfg, task_cfg, gps_cfg = ex.apply_overrides(RigConfig(), TaskConfig(), GPSConfig(), set_)
    progs = ex.build_programs(rig_cfg, task_cfg, gps_cfg, seeds)
    state = progs.init(ex.seed_keys(seed, seeds))
    what = "per condition" if per_condition else "max over conditions of |value|"
    typer.echo(f"first iterations, {seeds} seeds from {seed}, --set {' '.join(set_) or '(none)'}; {what}\n")
    head = "| iteration | seed | " + ("condition | " if per_condition else "")
    typer.echo(head + " | ".join(COLUMNS) + " | kept |\n|" + "---:|" * (len(COLUMNS) + 3 + per_condition))
    for i in range(iterations):
        state, m = progs.iteration(state)
        m = jax.device_get(m)
        rows = condition_rows(m) if per_condition else seed_rows(m)[:, None]
        for k, per_seed in enumerate(rows):
            for c, row in enumerate(per_seed):
                vals = " | ".join(f"{v:.3g}" for v in row[:-1])
                cond = f"{c} | " if per_condition else ""
                typer.echo(f"| {i + 1} | {seed + k} | {cond}{vals} | {'yes' if row[-1] else 'no'} |")


if __name__ == "__main__":
    app()
