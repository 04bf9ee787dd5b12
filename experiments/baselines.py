"""Run the baseline controllers on the task's conditions and print their errors.

    python experiments/baselines.py [--seed 0] [--noise 0.0]
    python experiments/baselines.py --draws 8 [--set rig.cup_radius_cm=5 --set task.pid_max_velocity=0.1 ...]

Without --draws: one rollout per condition, a table of errors and times per condition. With
--draws D: every condition under D scale-delay draws (gpsjax.evaluate.draw_keys(seed, D, N)),
one row per controller with the mean |error|, its split into per-fill bias and spread over
the draws, and how fast it pours (gpsjax.evaluate.flow_stats, as experiments/flow_rate.py).
--set takes pour.py's SECTION.FIELD=VALUE overrides of the rig and the task (a gps. one is
refused: no learning here). Beside a trained policy: experiments/evaluate.py.
"""

from __future__ import annotations

from typing import Optional

import typer

import gpsjax  # noqa: F401
import jax

from gpsjax.config import RigConfig, TaskConfig, check_compatible
from gpsjax.evaluate import (baseline_controllers, error_table, flow_markdown, flow_rows, run_controller,
                             time_to_target)
from gpsjax.rig.rig import make_rig
from gpsjax.experiment.cli import script_start

app = typer.Typer(add_completion=False, rich_markup_mode=None)
LABELS = {"PID": "PID on the delayed reading", "OnsetPour": "Onset pour (hand-tuned)"}


def configs(overrides) -> tuple[RigConfig, TaskConfig]:
    """The default rig and task with pour.py's --set overrides applied (ValueError naming a bad one)."""
    from gpsjax.experiment.configs import _moved, apply_overrides
    from gpsjax.gps import GPSConfig

    for item in overrides:
        if _moved(item).strip().startswith("gps."):  # the old spelling gps.cost.X is task.cost.X
            raise ValueError(f"--set {item!r}: the baselines take rig. and task. overrides only")
    rig_cfg, task_cfg, _ = apply_overrides(RigConfig(), TaskConfig(), GPSConfig(), list(overrides))
    check_compatible(rig_cfg, task_cfg)
    return rig_cfg, task_cfg


def draws_table(rig_cfg: RigConfig, task_cfg: TaskConfig, draws: int, seed: int, noise: float = 0.0) -> dict:
    """{label: flow_stats row} of the baselines on task_cfg's fills under `draws` delay draws."""
    ctrls = {LABELS[k]: c for k, c in baseline_controllers(rig_cfg, task_cfg, noise).items()}
    return flow_rows(make_rig(rig_cfg, task_cfg), ctrls, task_cfg.fills, draws, seed, task_cfg.dt)


@app.command()
def main(
    seed: int = typer.Option(0, help="PRNG seed of the rollouts (scale noise, FIR windows)."),
    noise: float = typer.Option(0.0, min=0.0, help="Exploration noise on the commands (rad/s)."),
    draws: int = typer.Option(0, min=0, help="Scale-delay draws per condition (0: one rollout each)."),
    overrides: Optional[list[str]] = typer.Option(None, "--set", metavar="KEY=VALUE",
                                                  help="rig.FIELD=VALUE or task.FIELD=VALUE (as pour.py's --set)."),
) -> None:
    """Roll out the PID baseline (the paper's initial controller) and the hand-tuned
    onset-pour baseline and print their errors."""
    script_start()  # the collector and the compilation cache, as pour.py's
    try:
        rig_cfg, task_cfg = configs(overrides or ())
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="'--set'") from None
    if draws:
        typer.echo(flow_markdown(draws_table(rig_cfg, task_cfg, draws, seed, noise)))
        return
    rig = make_rig(rig_cfg, task_cfg)
    key = jax.random.PRNGKey(seed)
    for k, ctrl in baseline_controllers(rig_cfg, task_cfg, noise).items():
        r = run_controller(rig, ctrl, task_cfg.fills, key)
        t = time_to_target(r.poured, task_cfg.target_g, task_cfg.dt)
        typer.echo(error_table(LABELS[k], task_cfg.fills, r.error, t) + "\n")


if __name__ == "__main__":
    app()
