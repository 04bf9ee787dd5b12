"""Write RESULTS.md from the runs' results.json and the baselines.

    python experiments/make_results.py [--main runs/pour] [--ablation runs/ablation_n1] [--baseline-seed 0]
        [--extra LABEL=DIR ...]
    python experiments/make_results.py --update docs [--update baselines]   # no runs needed

--update docs copies docs/status.md and docs/study.md (written by hand from the studies'
commands) into the existing RESULTS.md; --update baselines recomputes its Baselines section.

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
from gpsjax.tasks.pouring import baseline_controllers
from gpsjax.evaluate import run_controller
from gpsjax.experiment import summarize, upgrade_config
from gpsjax.rig.rig import make_rig
from gpsjax.experiment.cli import script_start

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
            f"{res['timing']['run_s']:.0f} s on {res['device']}, code at "
            f"{res.get('versions', {}).get('gpsjax_git') or '?'} |"]


# Rows of earlier runs of the same commands whose results.json were not kept (the runs/
# folder is not in git), copied from RESULTS.md as make_results wrote it then (1b96b5a).
RECORDED = [
    "| GPS, n = 4, same command, recorded (seed 0, 5 seed(s), 40 iterations) | 24, 19, 29, 8, never | "
    "never, 39, never, 38, never | 6.1 at 11 (max 29.6) | 38, 6, 5, 29, 40 | 5.9, 4.5, 8.4, 3.1, 9.8 / "
    "22.8, 9.2, 15.0, 7.8, 16.3 | 6.0 / 27.9 | 117 + 342 s on NVIDIA H200 (gpu, 1 device), code at 81e3c98 |",
    "| GPS, n = 1, same command, recorded (seed 0, 5 seed(s), 40 iterations) | 18, 3, 12, 9, 17 | "
    "never, 8, never, never, 40 | 4.0 at 26 (max 15.5) | 10, 3, 9, 7, 13 | 5.9, 1.2, 5.4, 5.6, 2.7 / "
    "13.7, 4.2, 11.6, 11.7, 6.1 | 4.8 / 17.1 | 109 + 331 s on NVIDIA H200 (gpu, 1 device), code at 81e3c98 |",
]


def load(d) -> dict | None:
    """The results.json in run directory d, or None when that run has not been made."""
    f = Path(d) / "results.json"
    return json.loads(f.read_text()) if f.exists() else None


def ablation_line(main: dict | None, ablation: dict | None) -> str:
    """The history ablation in words: seeds converged by iteration 33 and the final mean |error|."""
    got = {}
    for n, res in (("4", main), ("1", ablation)):
        if res is not None:
            got[n] = (summarize(res)["seeds_converged_by"]["seeds"], res["iterations"][-1]["mean_abs_error_g"],
                      np.asarray([r["mean_abs_error_g"] for r in res["iterations"]]))
    if len(got) < 2:
        return "- The history ablation has not been run."
    (c4, m4, s4), (c1, m1, s1) = got["4"], got["1"]
    k = min(len(s4), len(s1))
    lower = float(np.mean(s1[:k] < s4[:k]))
    return (f"- History ablation: {c4} (n = 4) against {c1} (n = 1) of 5 seeds had all 10 within "
            f"10 g by iteration 33; the final mean |error| is {m4:.1f} g (n = 4) against "
            f"{m1:.1f} g (n = 1), and n = 1's mean is the lower one in {lower:.0%} of the iterations "
            "(docs/figures/history_ablation.png). The recorded GPU runs (81e3c98, eta_max = 1e4) had n = 1 ahead on both "
            "(5 against 4 seeds). The paper found n = 4 clearly better; in this simulation 5 seeds "
            "do not settle it.")


STUDY_HEAD = "## Robustness on fixed delay draws"  # docs/study.md's first section
OLD_DEFAULTS_HEAD = "## The paper's experiment under the old defaults (issue 6)"


def baselines_lines(seed: int) -> list[str]:
    """RESULTS.md's Baselines section: both baselines, one noise-free rollout per condition
    under the rig key of `seed`, with the current defaults."""
    lines = ["## Baselines", "",
             f"`python experiments/baselines.py --seed {seed}` (no exploration noise):", "",
             "| controller | final mean / max abs error (g) | errors per condition (g) |", "|---|---|---|"]
    rig_cfg, task_cfg = RigConfig(), TaskConfig()
    rig = make_rig(rig_cfg, task_cfg)
    base = baseline_controllers(rig_cfg, task_cfg)
    limit = base["PID"].max_velocity
    for name, ctrl in [(f"PID on the delayed reading at {limit:g} rad/s (GPS's initial controller)", base["PID"]),
                       ("Onset pour (hand-tuned, knows the cup's geometry)", base["OnsetPour"])]:
        e = np.asarray(run_controller(rig, ctrl, task_cfg.fills, jax.random.PRNGKey(seed)).error)
        lines.append(f"| {name} | {np.abs(e).mean():.1f} / {np.abs(e).max():.1f} | "
                     + " ".join(f"{x:+.1f}" for x in e) + " |")
    return lines


def replace_section(text: str, start: str, end: str, new: str) -> str:
    """text with the part from the line `start` up to the line `end` (kept) replaced by new."""
    i, j = text.index(start), text.index(end)
    if j < i:
        raise ValueError(f"{end!r} comes before {start!r}")
    return text[:i] + new.strip() + "\n\n" + text[j:]


def from_docs(path: Path) -> str:
    """A file of docs/ as RESULTS.md holds it: its figure links made relative to the top."""
    return path.read_text().strip().replace("](figures/", "](docs/figures/")


def update(path: Path, parts, baseline_seed: int) -> str:
    """Rewrite parts of an existing RESULTS.md in place: "docs" (the status from
    docs/status.md and the studies from docs/study.md, as written) and "baselines" (recomputed)."""
    text = path.read_text()
    if "docs" in parts:
        text = replace_section(text, "# Results\n", OLD_DEFAULTS_HEAD,
                               "# Results\n\n" + from_docs(Path("docs/status.md")))
        study = from_docs(Path("docs/study.md"))
        if not study.startswith(STUDY_HEAD):
            raise ValueError(f"docs/study.md must begin with {STUDY_HEAD!r}")
        text = replace_section(text, STUDY_HEAD, "## Baselines", study)
    if "baselines" in parts:
        text = replace_section(text, "## Baselines", "## Figures", "\n".join(baselines_lines(baseline_seed)))
    path.write_text(text)
    return text


def main():
    script_start()  # the collector and the compilation cache, as pour.py's
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--main", default="runs/pour")
    p.add_argument("--ablation", default="runs/ablation_n1")
    p.add_argument("--baseline-seed", type=int, default=0)
    p.add_argument("--extra", action="append", default=[], metavar="LABEL=DIR",
                   help="another run to tabulate under the main ones (repeatable)")
    p.add_argument("--update", action="append", choices=["docs", "baselines"], default=[],
                   help="only rewrite these parts of the existing RESULTS.md (repeatable): the "
                        "status and studies from docs/, or the baselines; no runs needed")
    a = p.parse_args()
    if a.update:
        update(Path("RESULTS.md"), a.update, a.baseline_seed)
        print(f"updated {', '.join(a.update)} in RESULTS.md")
        return
    status = Path("docs/status.md")  # where GPS stands under the current defaults, kept as written
    lines = ["# Results", ""]
    if status.is_file():
        lines += [from_docs(status), "",
                  OLD_DEFAULTS_HEAD, ""]
    lines += ["Made by `python experiments/make_results.py` from the runs below; rerun it after rerunning them.",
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
    results = {d: load(d) for d in (a.main, a.ablation)}
    for name, d in runs.items():
        if results[d] is not None:
            lines += run_rows(name, results[d])
        else:
            lines.append(f"| {name} | not run | | | | | | |")
    for item in a.extra:
        label, _, d = item.rpartition("=")
        lines += run_rows(label, load(d))
    lines += RECORDED
    if results[a.main] is not None:
        sc = summarize(results[a.main])["seeds_converged_by"]
        met = sc["of"] >= 5 and sc["seeds"] >= 4
        lines += ["", f"**Target** (issue 6): all 10 conditions within ±10 g by iteration 33 for at "
                  f"least 4 of 5 seeds. The main run: {sc['seeds']} of {sc['of']} seed(s) had all 10 "
                  f"within ±10 g by iteration {sc['iteration']}: "
                  + ("**met**." if met else "**not met**.")
                  + " The recorded n = 4 run (GPU, 81e3c98): 4 of 5 by iteration 33.",
                  "", "Read with care:",
                  "- The held policy's errors still move with the drawn scale delay, so the "
                  "conditions rarely *stay* within 10 g; the generalization column shows the same "
                  "spread on 50 new fills.",
                  ablation_line(results[a.main], results[a.ablation]),
                  "- The last column names the device and the code of each run. The same command "
                  "on another device or at another commit need not give the same numbers even where "
                  "the code changed them only by rounding: a run branches on cost comparisons (a step "
                  "kept or rejected), and a rounding difference can tip one. The two n = 4 runs with "
                  "eta_max = 1e4 (CPU at 0f50da5, GPU at 81e3c98) are such a pair (the code between "
                  "them batched the rollouts, same numbers to 1e-13 on a short run): read their "
                  "spread (3 against 4 seeds) as the run-to-run spread of the method, of which 5 seeds "
                  "are a small sample. \"-dirty\": uncommitted changes in gpsjax/ when the run started "
                  "(here the cache-key and --set fixes of d51973c, which do not touch the numbers).",
                  "- The default eta_max = 1e3 was chosen from one 5-seed CPU run each: eta_max = 1e4 "
                  "(3 of 5 seeds by iteration 33), 1e3 (4 of 5), and samples_per_iteration = 8 with "
                  "eta_max = 1e4 (3 of 5 by iteration 30, when it was stopped). Most iterations are "
                  "rejected, so eta sits at eta_max for most of a run and sets the late step size."]
    study = Path("docs/study.md")  # the multi-seed studies (experiments/study_table.py), kept as written
    if study.is_file():
        lines += ["", from_docs(study)]
    lines += ["", *baselines_lines(a.baseline_seed)]
    lines += ["", "## Figures", "",
              "The paper's Figure 3, drawn by the runs above and copied to docs/figures/ by this script.", ""]
    figdir = Path("docs/figures")
    loaded = {f"n = {upgrade_config(r['config'])['gps']['history']}": r for r in results.values() if r is not None}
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
