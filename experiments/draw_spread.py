"""Bias or spread: what a multi-seed run's error is made of, per seed, on its fixed eval draws.

    python experiments/draw_spread.py LABEL=RUN_DIR [LABEL=RUN_DIR ...] [--at N]

For the held policy at the last iteration (or iteration N) of each run, from results.json's
eval_errors_g ([K, N, D]: every condition on the run's D fixed scale-delay draws): per seed, the
mean |error|, the RMS over the fills of each fill's mean error over the draws (the policy's
bias) and the mean over the fills of the error's sd over the draws (its sensitivity to the
delay). A policy whose error is spread, not bias, depends on when the delayed reading arrives.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def decompose(e):
    """e: [N, D] one seed's errors (conditions x draws) -> (mean |e|, RMS bias over the
    conditions, mean sd over the draws)."""
    e = np.asarray(e, np.float64)
    return float(np.mean(np.abs(e))), float(np.sqrt(np.mean(e.mean(1) ** 2))), float(np.mean(e.std(1)))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="LABEL=RUN_DIR")
    p.add_argument("--at", type=int, default=None, help="read each run at this iteration")
    a = p.parse_args()
    print("| run | iteration | seed | mean abs error (g) | bias: RMS over fills (g) | spread: sd over draws (g) |")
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
        for k, e in enumerate(ev):
            m, b, s = decompose(e)
            print(f"| {label} | {row['iteration']} | {k} | {m:.2f} | {b:.2f} | {s:.2f} |")


if __name__ == "__main__":
    main()
