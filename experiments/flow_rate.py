"""How fast each controller pours, and how its error splits into a per-fill bias and a
spread over scale-delay draws.

    python experiments/flow_rate.py RUN_DIR [--seeds 0,1,2,3,4] [--draws 16] [--key-seed 7] [--out FILE]

Each listed seed's final policy (gpsjax.load_policy) and the onset pour are rolled out in one
program on the run's training fills under the same `--draws` delay draws
(gpsjax.evaluate.draw_keys). Per controller: mean |error|; the rms of the per-fill mean
error over the draws (bias) and of the per-fill standard deviation over the draws (spread);
the peak flow (g/s, the true grams poured per control step over dt); the mean flow over the
last `--end-steps` steps with flow before it stops; the step at which the flow stops. A
controller whose spread is large while it pours fast leaves the delay's variation to chance:
the scale's reading arrives after the pour is over. Prints a markdown table and writes
--out (JSON; default RUN_DIR/evaluation/flow_rate.json).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer

import gpsjax  # noqa: F401  (float64)
from gpsjax.evaluate import flow_markdown
from gpsjax.experiment import write_json

app = typer.Typer(add_completion=False, rich_markup_mode=None)


@app.command()
def main(run_dir: Path, seeds: str = typer.Option("0,1,2,3,4", help="Seeds of the run, comma-separated."),
         draws: int = typer.Option(16, help="Scale-delay draws per fill."),
         key_seed: int = typer.Option(7, help="draw_keys' seed."),
         end_steps: int = typer.Option(4, help="Steps before the stop over which the end flow is averaged."),
         out: Optional[Path] = typer.Option(None, help="JSON file (default RUN_DIR/evaluation/flow_rate.json).")):
    from gpsjax import evaluate as ev
    from gpsjax.rig.rig import make_rig
    from gpsjax.tasks.pouring import baseline_controllers
    from gpsjax.trained import load_policy

    try:
        seed_list = [int(s) for s in seeds.split(",")]
    except ValueError:
        raise typer.BadParameter(f"--seeds={seeds!r}: want comma-separated integers") from None
    pols = [load_policy(run_dir, seed=s) for s in seed_list]
    rig_cfg, task_cfg = pols[0].rig_cfg, pols[0].task_cfg
    ctrls = {**{f"GPS seed {s}": p for s, p in zip(seed_list, pols)},
             "OnsetPour": baseline_controllers(rig_cfg, task_cfg)["OnsetPour"]}
    rows = ev.flow_rows(make_rig(rig_cfg, task_cfg), ctrls, task_cfg.fills, draws, key_seed, task_cfg.dt, end_steps)
    print(flow_markdown(rows))
    out = out or Path(run_dir) / "evaluation" / "flow_rate.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out, {"run_dir": str(run_dir), "draws": draws, "key_seed": key_seed, "dt": task_cfg.dt,
                     "end_steps": end_steps, "controllers": rows})
    print(f"wrote {out}")


if __name__ == "__main__":
    app()
