"""Evaluate a trained policy beside the baselines, on its rig or any other.

    python experiments/evaluate.py runs/pour                     # the run's rig and fills, 10 delay draws
    python experiments/evaluate.py runs/pour --draws 50 --fills 210,250,330,390 --cup-radius 4.5
    python experiments/evaluate.py runs/pour --animate           # + pour.gif: three of the pours
    python experiments/evaluate.py --help

The saved policy (gpsjax.load_policy(RUN_DIR, seed, step)), PID and the onset pour
(gpsjax.tasks.baselines; the onset pour knows the evaluated cup) are rolled out in one
program on the same fills and the same delay draws (rig keys PRNGKey(key_seed + d),
gpsjax.evaluate.draw_keys). Rig and task options default to the run's own. Prints a
table (mean, 90th percentile and max of |error|, fraction within +-10 g), and writes
to OUT (default RUN_DIR/evaluation): evaluation.json, error_distribution.png and, with
--animate, pour.gif. A bad RUN_DIR or option exits non-zero with a message.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Optional

import numpy as np
import typer

import gpsjax  # noqa: F401  (float64)
from gpsjax.config import check_compatible
from gpsjax.evaluate import baseline_controllers, compare_controllers, comparison_table
from gpsjax.experiment import TOLERANCE_G, _diff, apply_overrides, config_to_json, versions, write_json
from gpsjax.experiment.cli import _bad, script_start

app = typer.Typer(add_completion=False, rich_markup_mode=None,
                  help="Evaluate a trained GPS policy beside the PID and onset-pour baselines.")

POLICY = "GPS policy"


def parse_fills(text: Optional[str]) -> Optional[list[float]]:
    """'200,250.5,300' -> [200.0, 250.5, 300.0]; None -> None. BadParameter on anything else."""
    if text is None:
        return None
    try:
        fills = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise typer.BadParameter(f"{text!r}: expected grams separated by commas, e.g. 200,300,400",
                                 param_hint="'--fills'") from None
    if not fills or not all(np.isfinite(fills)):
        raise typer.BadParameter(f"{text!r}: expected at least one finite fill (g)", param_hint="'--fills'")
    return fills


def eval_configs(policy, rig_kw: dict, task_kw: dict, overrides=(), fills=None):
    """The evaluated (rig_cfg, task_cfg, fills [N]): the policy's own with the options given
    (None: unchanged) and the --set overrides (rig., task.); ValueError naming the bad one."""
    rig_cfg = dataclasses.replace(policy.rig_cfg, **{k: v for k, v in rig_kw.items() if v is not None})
    task_cfg = dataclasses.replace(policy.task_cfg, **{k: v for k, v in task_kw.items() if v is not None})
    if any(item.strip().startswith("gps.") for item in overrides):
        raise ValueError(f"--set {' '.join(overrides)!r}: only rig. and task. fields change an evaluation")
    rig_cfg, task_cfg, gps_cfg = apply_overrides(rig_cfg, task_cfg, _gps_placeholder(policy.history), overrides)
    if gps_cfg.history != policy.history:
        raise ValueError(f"history={gps_cfg.history}: the policy was trained with n={policy.history} "
                         f"and takes only that")
    check_compatible(rig_cfg, task_cfg)
    if fills is None:
        return rig_cfg, task_cfg, task_cfg.fills
    try:  # the fills as the task's range: above the target, within the cup
        check_compatible(rig_cfg, dataclasses.replace(task_cfg, fill_min_g=min(fills),
                                                      fill_max_g=max(fills)))
    except ValueError as e:
        raise ValueError(f"--fills {','.join(f'{f:g}' for f in fills)}: {e}") from None
    if min(fills) <= task_cfg.target_g:
        raise ValueError(f"--fills {min(fills):g}: every fill must exceed the target "
                         f"({task_cfg.target_g:g} g)")
    return rig_cfg, task_cfg, np.asarray(fills, np.float64)


def _gps_placeholder(history: int):
    from gpsjax.gps import GPSConfig

    return GPSConfig(history=history)


def _fail(e: Exception) -> typer.BadParameter:
    """A ValueError as a usage error naming the option (--fills and the rest as pour.py)."""
    if str(e).startswith("--fills"):
        return typer.BadParameter(str(e).split(": ", 1)[1], param_hint="'--fills'")
    return _bad(e)


def evaluation_json(policy, rig_cfg, task_cfg, summary: dict) -> dict:
    """evaluation.json: which policy, the configs evaluated and what differs from training, the
    errors (gpsjax.evaluate.compare_controllers), versions."""
    rig_j, task_j = config_to_json(rig_cfg), config_to_json(task_cfg)
    return {"run_dir": str(policy.run_dir), "seed": policy.seed, "iteration": policy.iteration,
            "history": policy.history, "rig": rig_j, "task": task_j,
            "changed_from_training": _diff({"rig": policy.config["rig"], "task": policy.config["task"]},
                                           {"rig": rig_j, "task": task_j}),
            **summary, "versions": versions()}


def per_fill_table(summary: dict) -> str:
    """fill | mean |error| of each controller, one row per fill."""
    names = list(summary["controllers"])
    lines = ["| fill (g) | " + " | ".join(f"{n}: mean / max abs (g)" for n in names) + " |",
             "|---:|" + "---:|" * len(names)]
    for i, f in enumerate(summary["fills_g"]):
        cells = [summary["controllers"][n]["per_fill"][i] for n in names]
        lines.append(f"| {f:.1f} | " + " | ".join(f"{c['mean_abs_error_g']:.1f} / {c['max_abs_error_g']:.1f}"
                                                   for c in cells) + " |")
    return "\n".join(lines)


def _animate(rollouts, summary, rig_cfg, task_cfg, policy, path: Path, render: str) -> str:
    """pour.gif of the policy's draw-0 pours on the smallest, the median and the largest fill."""
    from gpsjax.animation import animate_pours, cup_frames

    fills = np.asarray(summary["fills_g"])
    order = np.argsort(fills)
    pick = sorted({int(order[0]), int(order[len(order) // 2]), int(order[-1])}, key=lambda i: fills[i])
    c = list(summary["controllers"]).index(POLICY)
    one = type(rollouts)(*(np.asarray(a)[c, 0, pick] for a in rollouts))  # the policy, draw 0: [F, ...]
    frames, note = cup_frames(rig_cfg, one.angle, render)
    animate_pours(one, fills[pick], path, rig_cfg, task_cfg, frames=frames,
                  title=f"GPS policy after iteration {policy.iteration} (seed {policy.seed}), draw 0")
    return note


@app.command()
def main(
    run_dir: Path = typer.Argument(..., metavar="RUN_DIR", help="A run's output directory (pour.py --out), with checkpoints/."),
    seed: Optional[int] = typer.Option(None, help="Which seed of the run (default: its first)."),
    step: Optional[int] = typer.Option(None, min=1, help="Checkpoint (GPS iteration) to load (default: "
                                       "the latest)."),
    draws: int = typer.Option(10, min=1, help="Delay draws per fill (rig keys PRNGKey(key-seed + d)): "
                              "scale window and noise, the same for every controller."),
    fills: Optional[str] = typer.Option(None, help="Fills to evaluate, grams separated by commas "
                                        "(default: the task's conditions, see --conditions)."),
    key_seed: int = typer.Option(0, min=0, help="Seed of the delay draws."),
    conditions: Optional[int] = typer.Option(None, help="Task: fills evenly spaced over [fill-min, "
                                             "fill-max] (default: the run's)."),
    target: Optional[float] = typer.Option(None, help="Task: grams to pour."),
    fill_min: Optional[float] = typer.Option(None, help="Task: smallest fill (g)."),
    fill_max: Optional[float] = typer.Option(None, help="Task: largest fill (g)."),
    horizon: Optional[int] = typer.Option(None, help="Task: T, control steps per rollout."),
    rate_hz: Optional[float] = typer.Option(None, help="Task: control rate (Hz)."),
    cup_radius: Optional[float] = typer.Option(None, help="Rig: the cup's radius (cm)."),
    cup_height: Optional[float] = typer.Option(None, help="Rig: the cup's height (cm)."),
    scale_window_min: Optional[float] = typer.Option(None, help="Rig: shortest moving-average window "
                                                     "of the scale (s)."),
    scale_window_max: Optional[float] = typer.Option(None, help="Rig: longest one (s)."),
    scale_noise: Optional[float] = typer.Option(None, help="Rig: std of the scale's noise (g)."),
    overrides: Optional[list[str]] = typer.Option(None, "--set", metavar="KEY=VALUE", help="Any other "
                                                  "rig. or task. field, as pour.py's --set. Repeatable."),
    out: Optional[Path] = typer.Option(None, help="Output directory (default: RUN_DIR/evaluation)."),
    figure: bool = typer.Option(True, help="Write error_distribution.png."),
    animate: bool = typer.Option(False, help="Write pour.gif: the policy's pours on the smallest, "
                                 "median and largest fill (draw 0)."),
    render: str = typer.Option("auto", help="The animation's cup: auto (a MuJoCo render where a GL "
                               "backend exists, else drawn), mujoco, draw."),
) -> None:
    """Roll the saved policy of RUN_DIR and both baselines out on the same fills and delay
    draws; print the table and write evaluation.json (+ the figure, + the animation)."""
    script_start()  # the collector and the compilation cache, as pour.py's
    from gpsjax.animation import RENDER_MODES
    from gpsjax.rig.rig import make_rig
    from gpsjax.trained import load_policy, run_config

    if render not in RENDER_MODES:
        raise typer.BadParameter(f"{render!r}: must be one of {', '.join(RENDER_MODES)}",
                                 param_hint="'--render'")
    fill_list = parse_fills(fills)
    try:
        if seed is None:
            seed = int(run_config(run_dir)["experiment"]["seed"])
        policy = load_policy(run_dir, seed=seed, step=step)
    except (OSError, ValueError) as e:  # a missing or unreadable run; a seed or step it lacks
        msg = str(e)
        hint = "'--seed'" if msg.startswith("seed=") else "'--step'" if msg.startswith("step=") else "RUN_DIR"
        raise typer.BadParameter(msg, param_hint=hint) from None
    try:
        rig_cfg, task_cfg, fill_arr = eval_configs(
            policy, {"cup_radius_cm": cup_radius, "cup_height_cm": cup_height,
                     "scale_window_min_s": scale_window_min, "scale_window_max_s": scale_window_max,
                     "scale_noise_g": scale_noise},
            {"num_conditions": conditions, "target_g": target, "fill_min_g": fill_min,
             "fill_max_g": fill_max, "horizon": horizon, "rate_hz": rate_hz},
            overrides or (), fill_list)
    except ValueError as e:
        raise _fail(e) from None
    out = Path(run_dir) / "evaluation" if out is None else out

    ctrls = {POLICY: policy, **baseline_controllers(rig_cfg, task_cfg)}
    summary, rollouts = compare_controllers(make_rig(rig_cfg, task_cfg), ctrls, fill_arr, draws,
                                            key_seed, TOLERANCE_G)
    result = evaluation_json(policy, rig_cfg, task_cfg, summary)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "evaluation.json", result)

    changed = result["changed_from_training"]
    typer.echo(f"{run_dir}: seed {policy.seed}, iteration {policy.iteration}, history n = {policy.history}; "
               f"{len(fill_arr)} fills x {draws} delay draws; "
               + (f"changed from training: {'; '.join(changed)}" if changed else "the training rig and task"))
    typer.echo("\n" + comparison_table({n: c["errors_g"] for n, c in summary["controllers"].items()},
                                       TOLERANCE_G) + "\n")
    typer.echo(per_fill_table(summary) + "\n")
    written = [out / "evaluation.json"]
    if figure:
        from gpsjax import plots

        plots.plot_error_distribution(result, out / "error_distribution.png")
        written.append(out / "error_distribution.png")
    if animate:
        note = _animate(rollouts, summary, rig_cfg, task_cfg, policy, out / "pour.gif", render)
        written.append(out / "pour.gif")
        typer.echo(f"animation: {note}")
    typer.echo("wrote " + ", ".join(map(str, written)))


if __name__ == "__main__":
    app()
