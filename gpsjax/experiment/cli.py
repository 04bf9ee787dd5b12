"""The command line: ``python experiments/pour.py --help`` (the typer app ``app``).

The only module of gpsjax that imports typer; ``gpsjax.experiment`` loads it on first use
of ``gpsjax.experiment.app``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

import gpsjax
from gpsjax.config import RigConfig, TaskConfig
from gpsjax.experiment.configs import MANY_SEEDS, apply_overrides, validate
from gpsjax.experiment.loop import NonFiniteError, run_experiment
from gpsjax.experiment.results import default_cache_dir, use_compilation_cache
from gpsjax.gps import GPSConfig
from gpsjax.tasks.pouring import TOLERANCE_G

app = typer.Typer(add_completion=False, rich_markup_mode=None,
                  help="Guided policy search on the simulated pouring rig (the paper's experiment).")

_D_RIG, _D_TASK, _D_GPS = RigConfig(), TaskConfig(), GPSConfig()

# config field -> the option that sets it, to name the option in error messages
_OPTION_OF = {
    "history": "--history", "num_conditions": "--conditions", "target_g": "--target",
    "fill_min_g": "--fill-min", "fill_max_g": "--fill-max", "horizon": "--horizon",
    "rate_hz": "--rate-hz", "cup_radius_cm": "--cup-radius", "cup_height_cm": "--cup-height",
    "scale_window_min_s": "--scale-window-min", "scale_window_max_s": "--scale-window-max",
    "scale_noise_g": "--scale-noise", "inner_steps": "--inner-steps", "iterations": "--iterations",
    "seeds": "--seeds", "seed": "--seed", "eval_fills": "--eval-fills", "max_to_keep": "--max-to-keep",
    "checkpoint_every": "--checkpoint-every",
    "devices": "--devices", "out": "--out", "seed_chunk": "--seed-chunk",
}


def _bad(e: Exception) -> typer.BadParameter:
    """A config's ValueError ("field=value: why") as a usage error naming the option."""
    msg = str(e)
    head = msg.split(":", 1)[0]
    if head.startswith("--set"):
        return typer.BadParameter(msg, param_hint="'--set'")
    field = head.split("=", 1)[0].strip() if "=" in head else None
    hint = _OPTION_OF.get(field)
    return typer.BadParameter(msg, param_hint=f"'{hint}'" if hint else None)


# option -> its help text (the signature of main below stays one line per option)
_HELP = {
    "iterations": "GPS iterations to run (in all, counting resumed ones).",
    "seed": "Seed of the first run (PRNGKey(seed)).",
    "seeds": "Independent runs, vmapped in one program; run k uses seed + k.",
    "history": "n: states in the policy's and the dynamics' input (the current one + n - 1 previous).",
    "conditions": "Training conditions: initial fills evenly spaced over [fill-min, fill-max].",
    "target": "Grams to pour (below --fill-min).",
    "fill_min": "Smallest initial fill (g).",
    "fill_max": "Largest initial fill (g), at most the cup's capacity pi R^2 H.",
    "horizon": "T: control steps per rollout.",
    "rate_hz": "Control rate (Hz); a whole number of scale samples per step.",
    "cup_radius": "Rig: the cup's radius (cm).",
    "cup_height": "Rig: the cup's height (cm).",
    "scale_window_min": "Rig: shortest moving-average window of the scale (s), drawn per rollout.",
    "scale_window_max": "Rig: longest one (s).",
    "scale_noise": "Rig: std of the scale's reading noise (g).",
    "eval_fills": "Generalization: evaluate the final policy on this many fills drawn uniformly from "
                  "[fill-min, fill-max] (fixed seed, no training condition); 0 skips it.",
    "out": "Output directory: results.json, errors.csv, fig3a_errors.png, fig3b_mean_std.png, checkpoints/.",
    "resume": "Continue from the latest checkpoint in OUT (which must come from the same config); "
              "from scratch if there is none.",
    "overwrite": "Delete the checkpoints in OUT and start afresh.",
    "progress": "Show a progress bar (mean and max |error|).",
    "figures": "Draw Figure 3 into OUT at the end.",
    "animate": "Write OUT/pour.gif at the end: the final policy (seed SEED) pouring three fills "
               "(gpsjax.animation.animate_run).",
    "max_to_keep": "Checkpoints kept (the latest ones).",
    "checkpoint_every": "Checkpoint every N-th iteration and the last (a resume recomputes the ones after the "
                        "latest checkpoint, to the same results): for many seeds, whose checkpoint is large "
                        "(about 0.8 GB at 1,024).",
    "keep_going": "Run through iterations whose health check finds NaN or inf (recorded as null with a "
                  "status in results.json); by default the run stops at the first one.",
    "inner_steps": "iLQG + policy-fit pairs per iteration (default: GPSConfig's).",
    "devices": "Devices to split the seeds over (each runs seeds / devices of them); must divide --seeds. "
               "Default: the most of JAX's devices that divide --seeds.",
    "seed_chunk": "Seeds each device runs at a time, the rest waiting in a loop (below seeds / devices it must "
                  "divide that; at or above it, all run at once). For more seeds than fit in memory at once "
                  "(4,096 did not on a 141 GB H200; 512 at a time did). Default: all at once.",
    "compilation_cache": "Keep compiled programs in JAX's persistent cache (--cache-dir), and the traced "
                         "ones (jax.export) in its gpsjax_programs/, so a rerun of a configuration "
                         "starts at once.",
    "cache_dir": "The compilation cache's folder (default $XDG_CACHE_HOME/gpsjax/jax, i.e. ~/.cache/gpsjax/jax).",
    "many_seeds": "Settings for a study of many seeds: float32 Adam steps and sample noise in the policy "
                  "fits, minibatches of 512 there, 2 eval draws (README; --set applies after them). "
                  "Not the defaults.",
    "overrides": "Advanced: override any config field, SECTION.FIELD=VALUE with SECTION rig, task or gps "
                 "(nested: gps.policy_fit.num_steps=50), VALUE as JSON. Repeatable; applied after the "
                 "other options.",
}


@app.command()
def main(
    iterations: int = typer.Option(40, help=_HELP["iterations"]),
    seed: int = typer.Option(0, help=_HELP["seed"]),
    seeds: int = typer.Option(1, help=_HELP["seeds"]),
    history: int = typer.Option(_D_GPS.history, help=_HELP["history"]),
    conditions: int = typer.Option(_D_TASK.num_conditions, help=_HELP["conditions"]),
    target: float = typer.Option(_D_TASK.target_g, help=_HELP["target"]),
    fill_min: float = typer.Option(_D_TASK.fill_min_g, help=_HELP["fill_min"]),
    fill_max: float = typer.Option(_D_TASK.fill_max_g, help=_HELP["fill_max"]),
    horizon: int = typer.Option(_D_TASK.horizon, help=_HELP["horizon"]),
    rate_hz: float = typer.Option(_D_TASK.rate_hz, help=_HELP["rate_hz"]),
    cup_radius: float = typer.Option(_D_RIG.cup_radius_cm, help=_HELP["cup_radius"]),
    cup_height: float = typer.Option(_D_RIG.cup_height_cm, help=_HELP["cup_height"]),
    scale_window_min: float = typer.Option(_D_RIG.scale_window_min_s, help=_HELP["scale_window_min"]),
    scale_window_max: float = typer.Option(_D_RIG.scale_window_max_s, help=_HELP["scale_window_max"]),
    scale_noise: float = typer.Option(_D_RIG.scale_noise_g, help=_HELP["scale_noise"]),
    eval_fills: int = typer.Option(50, help=_HELP["eval_fills"]),
    out: Path = typer.Option(Path("runs/pour"), help=_HELP["out"]),
    resume: bool = typer.Option(False, help=_HELP["resume"]),
    overwrite: bool = typer.Option(False, help=_HELP["overwrite"]),
    progress: bool = typer.Option(True, help=_HELP["progress"]),
    figures: bool = typer.Option(True, help=_HELP["figures"]),
    animate: bool = typer.Option(False, help=_HELP["animate"]),
    max_to_keep: int = typer.Option(3, help=_HELP["max_to_keep"]),
    checkpoint_every: int = typer.Option(1, help=_HELP["checkpoint_every"]),
    keep_going: bool = typer.Option(False, "--keep-going", help=_HELP["keep_going"]),
    inner_steps: Optional[int] = typer.Option(None, hidden=True, help=_HELP["inner_steps"]),
    devices: Optional[int] = typer.Option(None, help=_HELP["devices"]),
    seed_chunk: Optional[int] = typer.Option(None, help=_HELP["seed_chunk"]),
    compilation_cache: bool = typer.Option(True, help=_HELP["compilation_cache"]),
    cache_dir: Path = typer.Option(None, help=_HELP["cache_dir"], show_default=False),
    many_seeds: bool = typer.Option(False, "--many-seeds", help=_HELP["many_seeds"]),
    overrides: Optional[list[str]] = typer.Option(None, "--set", metavar="KEY=VALUE", help=_HELP["overrides"]),
) -> None:
    """Run guided policy search on the pouring rig, write the results, the figures and
    checkpoints to OUT, and print a summary. Bad values fail before anything is written."""
    gpsjax.tune_gc()
    try:
        rig_cfg, task_cfg, gps_cfg = _configs(cup_radius, cup_height, scale_window_min, scale_window_max,
                                              scale_noise, horizon, rate_hz, conditions, fill_min, fill_max,
                                              target, history, inner_steps,
                                              (MANY_SEEDS if many_seeds else ()) + tuple(overrides or ()))
        validate(rig_cfg, task_cfg, gps_cfg, iterations=iterations, seeds=seeds, seed=seed,
                 eval_fills=eval_fills)
        if compilation_cache:
            use_compilation_cache(cache_dir or default_cache_dir())
        res = run_experiment(rig_cfg, task_cfg, gps_cfg, iterations=iterations, seeds=seeds, seed=seed,
                             out=out, resume=resume, overwrite=overwrite, eval_fills=eval_fills,
                             progress=progress, figures=figures, max_to_keep=max_to_keep,
                             checkpoint_every=checkpoint_every, devices=devices,
                             stop_on_nonfinite=not keep_going, seed_chunk=seed_chunk)
    except ValueError as e:
        raise _bad(e) from None
    except NonFiniteError as e:
        typer.echo(f"Error: {e}", err=True)
        raise typer.Exit(3) from None
    _summary(res, out)
    if animate:
        from gpsjax import animation
        typer.echo("animation in {} ({})".format(*animation.animate_run(out, seed)))


def script_start(cache_dir: Optional[Path] = None) -> Optional[str]:
    """What the CLI does before its work, for the experiment scripts beside it (evaluate.py,
    evaluate_seeds.py, diagnose.py, baselines.py, ...): Python's collector tuned
    (gpsjax.tune_gc) and JAX's persistent compilation cache on in cache_dir (default the
    CLI's, default_cache_dir()), so that a script's second run loads its programs instead of
    compiling them. -> the cache folder."""
    gpsjax.tune_gc()
    return use_compilation_cache(cache_dir or default_cache_dir())


def _configs(cup_radius, cup_height, scale_window_min, scale_window_max, scale_noise, horizon, rate_hz,
             conditions, fill_min, fill_max, target, history, inner_steps, overrides):
    """The options' configs, with the --set overrides applied."""
    rig_cfg = RigConfig(cup_radius_cm=cup_radius, cup_height_cm=cup_height,
                        scale_window_min_s=scale_window_min, scale_window_max_s=scale_window_max,
                        scale_noise_g=scale_noise)
    task_cfg = TaskConfig(horizon=horizon, rate_hz=rate_hz, num_conditions=conditions,
                          fill_min_g=fill_min, fill_max_g=fill_max, target_g=target)
    gps_kw = {"history": history}
    if inner_steps is not None:
        gps_kw["inner_steps"] = inner_steps
    return apply_overrides(rig_cfg, task_cfg, GPSConfig(**gps_kw), overrides or ())


def _summary(res: dict, out: Path) -> None:
    """The run's summary lines on stdout."""
    s, t = res["summary"], res["timing"]
    typer.echo(f"compile {t['compile_s']:.1f} s, run {t['run_s']:.1f} s on {res['device']}"
               + (f", seeds split over {res['devices_used']}" if res["devices_used"] > 1 else ""))
    fmt = lambda v: "nan" if v is None else f"{v:.2f}"
    if res["iterations"]:
        last = res["iterations"][-1]
        typer.echo(f"iteration {last['iteration']}: mean |error| {fmt(last['mean_abs_error_g'])} g, "
                   f"max {fmt(last['max_abs_error_g'])} g, std {fmt(last['std_error_g'])} g")
    typer.echo(f"converged (all within {TOLERANCE_G:g} g) at iteration: {s['converged_iteration']}")
    if res["generalization"]:
        g = res["generalization"]
        typer.echo(f"generalization on {len(g['fills_g'])} fills: mean |error| "
                   f"{fmt(g['mean_abs_error_g'])} g, max {fmt(g['max_abs_error_g'])} g")
    typer.echo(f"results in {out}")


if __name__ == "__main__":
    app()
