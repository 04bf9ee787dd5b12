"""Run the baseline controllers on the paper's 10 conditions and print their errors.

    python experiments/baselines.py [--seed 0] [--noise 0.0]

For another rig, other fills or many delay draws, beside a trained policy:
experiments/evaluate.py.
"""

from __future__ import annotations

import typer

import gpsjax  # noqa: F401
import jax

from gpsjax.config import RigConfig, TaskConfig
from gpsjax.evaluate import baseline_controllers, error_table, run_controller, time_to_target
from gpsjax.rig.rig import make_rig

app = typer.Typer(add_completion=False)


@app.command()
def main(
    seed: int = typer.Option(0, help="PRNG seed of the rollouts (scale noise, FIR windows)."),
    noise: float = typer.Option(0.0, min=0.0, help="Exploration noise on the commands (rad/s)."),
) -> None:
    """Roll out the PID baseline (the paper's initial controller) and the hand-tuned
    onset-pour baseline on the default task and print one table for each."""
    rig_cfg, task_cfg = RigConfig(), TaskConfig()
    rig = make_rig(rig_cfg, task_cfg)
    labels = {"PID": "PID on the delayed reading", "OnsetPour": "Onset pour (hand-tuned)"}
    ctrls = {labels[k]: c for k, c in baseline_controllers(rig_cfg, task_cfg, noise).items()}
    key = jax.random.PRNGKey(seed)
    for name, ctrl in ctrls.items():
        r = run_controller(rig, ctrl, task_cfg.fills, key)
        t = time_to_target(r.poured, task_cfg.target_g, task_cfg.dt)
        typer.echo(error_table(name, task_cfg.fills, r.error, t) + "\n")


if __name__ == "__main__":
    app()
