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


@app.command()
def main(seeds: int = typer.Option(10, min=1, help="Seeds, vmapped."),
         seed: int = typer.Option(0, min=0, help="First seed."),
         iterations: int = typer.Option(1, min=1, help="Iterations to run."),
         set_: List[str] = typer.Option([], "--set", help="SECTION.FIELD=VALUE, as pour.py's.")) -> None:
    rig_cfg, task_cfg, gps_cfg = ex.apply_overrides(RigConfig(), TaskConfig(), GPSConfig(), set_)
    progs = ex.build_programs(rig_cfg, task_cfg, gps_cfg, seeds)
    state = progs.init(ex.seed_keys(seed, seeds))
    typer.echo(f"first iterations, {seeds} seeds from {seed}, --set {' '.join(set_) or '(none)'}; "
               "max over conditions of |value|\n")
    typer.echo("| iteration | seed | " + " | ".join(COLUMNS) + " | kept |\n|" + "---:|" * (len(COLUMNS) + 3))
    for i in range(iterations):
        state, m = progs.iteration(state)
        for k, row in enumerate(seed_rows(jax.device_get(m))):
            vals = " | ".join(f"{v:.3g}" for v in row[:-1])
            typer.echo(f"| {i + 1} | {seed + k} | {vals} | {'yes' if row[-1] else 'no'} |")


if __name__ == "__main__":
    app()
