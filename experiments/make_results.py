"""Write RESULTS.md from the runs' results.json and the baselines.

    python experiments/make_results.py [--main runs/pour] [--ablation runs/ablation_n1] [--baseline-seed 0]

The numbers come from these commands (each writes its --out directory):

    python experiments/pour.py --seeds 5 --out runs/pour                      # the main job, 5 seeds
    python experiments/pour.py --seeds 5 --history 1 --out runs/ablation_n1   # the history ablation
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import gpsjax  # noqa: F401
import jax
import numpy as np

from gpsjax.config import RigConfig, TaskConfig
from gpsjax.control.pid import PID, OnsetPour
from gpsjax.evaluate import run_controller
from gpsjax.experiment import summarize
from gpsjax.rig.rig import make_rig

PAPER = {"converged": "33 (from then on)", "std": "23", "final": "within 10 g (all 10)", "gen": "not measured"}


def _fmt(v):
    if v is None:
        return "never"
    if isinstance(v, list):
        return ", ".join(_fmt(x) for x in v)
    return f"{v:.1f}" if isinstance(v, float) else str(v)


def run_rows(name: str, res: dict) -> list[str]:
    s = summarize(res)
    g = res.get("generalization") or {}
    gen = (f"{g['mean_abs_error_g']:.1f} / {g['max_abs_error_g']:.1f}"
           if g.get("mean_abs_error_g") is not None else "-")
    seeds = res["config"]["experiment"]["seeds"]
    means = [r["mean_abs_error_g"] for r in res["iterations"]]
    best = int(np.argmin(means))
    return [f"| {name} (seed {res['config']['experiment']['seed']}, {seeds} seed(s), "
            f"{len(res['iterations'])} iterations) | {_fmt(s['converged_iteration'])} | "
            f"{_fmt(s['converged_stays_iteration'])} | "
            f"{means[best]:.1f} at {res['iterations'][best]['iteration']} "
            f"(max {res['iterations'][best]['max_abs_error_g']:.1f}) | "
            f"{_fmt(s['std_below_tol_stays_iteration'])} | {_fmt(s['final_mean_abs_error_g'])} / "
            f"{_fmt(s['final_max_abs_error_g'])} | {gen} | {res['timing']['compile_s']:.0f} + "
            f"{res['timing']['run_s']:.0f} s on {res['device']} |"]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--main", default="runs/pour")
    p.add_argument("--ablation", default="runs/ablation_n1")
    p.add_argument("--baseline-seed", type=int, default=0)
    a = p.parse_args()
    lines = ["# Results", "",
             "Made by `python experiments/make_results.py` from the runs below; rerun it after rerunning them.",
             "Errors are true grams poured (bowl + in flight at the end) minus the 100 g target.", "",
             "Lists are per seed. Every iteration's error is that of one noise-free rollout per condition, "
             "with the scale's delay drawn afresh: a policy that is within 10 g on one draw may miss "
             "on the next, so \"stays within\" is much stricter than \"first within\".", "",
             "| run | all 10 within ±10 g first at iteration | all 10 within ±10 g from iteration on "
             "| best mean abs error (g) at iteration | std < 10 g from iteration | final mean / max abs error (g) "
             "| generalization, 50 new fills: mean / max abs (g) | compile + run |",
             "|---|---|---|---|---|---|---|---|",
             f"| paper (real Baxter, n = 4) | {PAPER['converged']} | | | {PAPER['std']} | {PAPER['final']} | "
             f"{PAPER['gen']} | |"]
    runs = {"GPS, n = 4 (`python experiments/pour.py --seeds 5 --out runs/pour`)": a.main,
            "GPS, n = 1 (`python experiments/pour.py --seeds 5 --history 1 --out runs/ablation_n1`)": a.ablation}
    for name, d in runs.items():
        f = Path(d) / "results.json"
        if f.exists():
            lines += run_rows(name, json.loads(f.read_text()))
        else:
            lines.append(f"| {name} | not run | | | | | | |")
    main_res = Path(a.main) / "results.json"
    if main_res.exists():
        sc = summarize(json.loads(main_res.read_text()))["seeds_converged_by"]
        met = sc["of"] >= 5 and sc["seeds"] >= 4
        lines += ["", f"**Target** (issue 6): all 10 conditions within ±10 g by iteration 33 for at "
                  f"least 4 of 5 seeds. The main run: {sc['seeds']} of {sc['of']} seed(s) had all 10 "
                  f"within ±10 g by iteration {sc['iteration']}: "
                  + ("**met**." if met else "**not met**."),
                  "", "Read with care:",
                  "- The held policy's errors still move with the drawn scale delay, so the "
                  "conditions rarely *stay* within 10 g; the generalization column shows the same "
                  "spread on 50 new fills.",
                  "- In this simulation n = 1 converged earlier than n = 4, the opposite of the "
                  "paper's ablation. Not explained yet; one candidate is that the 16-D local models "
                  "(n = 4) are fitted from 5 rollouts per timestep and lean much harder on the prior "
                  "than the 4-D ones.",
                  "- The runs above were made on one GPU (the device column); the same commands run on "
                  "the CPU (about 25 min for 5 seeds on 2 cores) but need not give the same numbers: "
                  "a run branches on cost comparisons (a step kept or rejected), and another device's "
                  "float reductions can tip one. For the same reason a later commit that changes "
                  "the numbers only by rounding (each results.json names its commit in "
                  "versions.gpsjax_git) can give a run other numbers; rerun the commands to refresh "
                  "the table."]
    lines += ["", "## Baselines", "",
              f"`python experiments/baselines.py --seed {a.baseline_seed}` (no exploration noise):", "",
              "| controller | final mean / max abs error (g) | errors per condition (g) |", "|---|---|---|"]
    rig_cfg, task_cfg = RigConfig(), TaskConfig()
    rig = make_rig(rig_cfg, task_cfg)
    for name, ctrl in [("PID on the delayed reading (GPS's initial controller)",
                        PID(dt=task_cfg.dt, max_velocity=rig_cfg.max_velocity)),
                       ("Onset pour (hand-tuned, knows the cup's geometry)",
                        OnsetPour.for_configs(rig_cfg, task_cfg))]:
        e = np.asarray(run_controller(rig, ctrl, task_cfg.fills, jax.random.PRNGKey(a.baseline_seed)).error)
        lines.append(f"| {name} | {np.abs(e).mean():.1f} / {np.abs(e).max():.1f} | "
                     + " ".join(f"{x:+.1f}" for x in e) + " |")
    lines += ["", "## Figures", "",
              "The paper's Figure 3, drawn by the runs above and copied to docs/figures/ by this script.", ""]
    figdir = Path("docs/figures")
    loaded = {f"n = {json.loads((Path(d) / 'results.json').read_text())['config']['task']['history']}":
              json.loads((Path(d) / "results.json").read_text())
              for d in (a.main, a.ablation) if (Path(d) / "results.json").exists()}
    if loaded:
        from gpsjax import plots

        figdir.mkdir(parents=True, exist_ok=True)
        plots.plot_history_ablation(loaded, path=figdir / "history_ablation.png")
        lines.append(f"![{figdir}/history_ablation.png]({figdir}/history_ablation.png)")
    for d in (a.main, a.ablation):
        for fig in ("fig3a_errors.png", "fig3b_mean_std.png"):
            src = Path(d) / fig
            if src.exists():
                figdir.mkdir(parents=True, exist_ok=True)
                dst = figdir / f"{Path(d).name}_{fig}"
                shutil.copyfile(src, dst)
                lines.append(f"![{dst}]({dst})")
    Path("RESULTS.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
