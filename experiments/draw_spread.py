"""Bias or spread: what a multi-seed run's error is made of, per seed, on its fixed eval draws.

    python experiments/draw_spread.py LABEL=RUN_DIR [LABEL=RUN_DIR ...] [--at N]

For the held policy at the last iteration (or iteration N) of each run, from results.json's
eval_errors_g ([K, N, D]: every condition on the run's D fixed scale-delay draws): per seed, the
mean |error|, the RMS over the fills of each fill's mean error over the draws (the policy's
bias) and the RMS over the fills of the error's sd over the draws (its sensitivity to the
delay), as gpsjax.evaluate.bias_spread (flow_rate.py's) defines them. A policy whose error is spread, not bias, depends on when the delayed reading arrives.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from gpsjax.evaluate import bias_spread


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="LABEL=RUN_DIR")
    p.add_argument("--at", type=int, default=None, help="read each run at this iteration")
    a = p.parse_args()
    print("| run | iteration | seed | mean abs error (g) | bias: RMS over fills (g) | spread: RMS sd over draws (g) |")
    print("|---|---:|---:|---:|---:|---:|")
    for spec in a.runs:
        label, _, path = spec.partition("=")
        f = Path(path or label) / "results.json"
        if not f.exists():
            raise SystemExit(f"{str(f)!r}: no results.json there")
        rows = json.loads(f.read_text())["iterations"]
        row = rows[-1] if a.at is None else next((r for r in rows if r["iteration"] == a.at), None)
        if row is None:
            raise SystemExit(f"{label}: no iteration {a.at} (it has 1-{rows[-1]['iteration']})")
        ev = np.asarray(row["eval_errors_g"], np.float64)
        ev = ev[None] if ev.ndim == 2 else ev
        for k, e in enumerate(ev):  # e: [N, D]
            r = bias_spread(e.T)
            print(f"| {label} | {row['iteration']} | {k} | {r['mean_abs_error_g']:.2f} | "
                  f"{r['bias_rms_g']:.2f} | {r['spread_rms_g']:.2f} |")


if __name__ == "__main__":
    main()
