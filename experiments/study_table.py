"""A Markdown table comparing runs by distributions over their seeds.

    python experiments/study_table.py LABEL=RUN_DIR [LABEL=RUN_DIR ...] [--by 15] [--at 20]

Each RUN_DIR holds a results.json of a multi-seed run (pour.py --seeds K). Per run, over
its K seeds: the final held policy on the run's fixed eval draws (every condition x
gps.eval_draws scale-delay draws) as the mean over seeds with a 95 % interval (t
distribution), its 90th percentile of |error| and the fraction of rollouts within
+-10 g; how many seeds were converged (every draw of every condition within 10 g) at the
end, by iteration --by and from then on; the paper's single-rollout view at the end; and
what the steps did (kept, improved on the eval draws). With --at N every run is read as if
it had stopped after iteration N ("final" is then N), for runs of unequal length.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from gpsjax.experiment import mean_interval


def mean_ci(x) -> str:
    """'m ± h': the mean and the half-width of its 95 % t interval over the values x
    (gpsjax.experiment.mean_interval; None and non-finite entries left out)."""
    m, h = mean_interval(x)
    if not np.isfinite(m):
        return "-"
    return f"{m:.1f}" if h == 0 else f"{m:.1f} ± {h:.1f}"


def run_row(label: str, res: dict, by: int) -> str:
    rows = res["iterations"]
    K = res["config"]["experiment"]["seeds"]
    last = rows[-1]["eval"]
    conv = np.asarray([r["eval"]["converged"] for r in rows], bool)  # [I, K]
    its = np.asarray([r["iteration"] for r in rows])
    stays = [bool(np.all(conv[its >= by, k])) and (its >= by).any() for k in range(K)]
    single = np.abs(np.asarray([r["errors_g"] for r in rows][-1], np.float64)).reshape(K, -1)
    diag = [r["diagnostics"] for r in rows]
    kept = np.mean([d.get("accepted", np.nan) for d in diag])
    improved = [d.get("actual_improvement") for d in diag[1:]]
    return (f"| {label} | {K} | {mean_ci(last['mean_abs_error_g'])} | {mean_ci(last['p90_abs_error_g'])} | "
            f"{mean_ci(100 * np.asarray(last['within_tolerance']))} % | "
            f"{sum(bool(c) for c in last['converged'])} | {sum(stays)} | "
            f"{mean_ci(single.mean(1))} | {100 * kept:.0f} % | "
            f"{np.nanmean([x for x in improved if x is not None]):.0f} | "
            f"{res['device']}, {res.get('versions', {}).get('gpsjax_git') or '?'} |")


HEADER = ("| run | seeds | final mean abs error on the eval draws (g) | 90th percentile (g) | "
          "within ±10 g | seeds all within ±10 g at the end | seeds all within ±10 g from iteration "
          "{by} to the end | final single-rollout mean abs error (g) | steps kept | mean actual "
          "improvement of the cost | device, code |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="LABEL=RUN_DIR")
    p.add_argument("--by", type=int, default=15)
    p.add_argument("--at", type=int, default=None,
                   help="Read each run as if it had stopped after this iteration (runs of unequal length).")
    a = p.parse_args()
    if a.at is not None and a.at < 1:
        p.error(f"--at {a.at}: must be an iteration >= 1")
    lines = [HEADER.format(by=a.by)]
    for item in a.runs:
        label, _, d = item.rpartition("=")
        if not d:
            p.error(f"{item!r}: expected LABEL=RUN_DIR")
        f = Path(d) / "results.json"
        if not f.is_file():
            f = Path(d)  # a results.json given directly
        if not f.is_file():
            p.error(f"{item!r}: {d!r} holds no results.json (nor is one)")
        res = json.loads(f.read_text())
        if a.at is not None:
            if len(res["iterations"]) < a.at:
                p.error(f"{d!r} has {len(res['iterations'])} iterations, fewer than --at {a.at}")
            res["iterations"] = [r for r in res["iterations"] if r["iteration"] <= a.at]
        lines.append(run_row(label, res, a.by))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
