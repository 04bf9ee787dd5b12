"""The seed-scaling figure and its JSON from the logs of bench_speed runs (the lines
`gps K new {...}` that bench_speed prints after each measurement), for runs whose own
tables were not written or not fetched (a device call cut off, or its files left behind).

    python experiments/seed_figure_from_log.py LOG [LOG ...] --name NAME [--platform gpu]

Writes benchmarks/NAME_seed_scaling_PLATFORM.json and
docs/figures/NAME_seed_scaling_PLATFORM.png (bench_speed.seed_figure). Where a seed count
appears in several lines, the last one counts.
"""

from __future__ import annotations

import argparse
import ast
import json
import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

_LINE = re.compile(r"^gps (\d+) new (\{.*\})\s*$")


def seed_rows(lines) -> list[dict]:
    """[{"seeds", "new_rate", "old_rate": None}] from bench_speed's `gps K new {...}` lines,
    by seed count."""
    got = {}
    for line in lines:
        m = _LINE.match(line)
        if m:
            got[int(m.group(1))] = ast.literal_eval(m.group(2))["rate"]
    return [{"seeds": k, "new_rate": got[k], "old_rate": None} for k in sorted(got)]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("logs", nargs="+", type=Path)
    p.add_argument("--name", required=True)
    p.add_argument("--platform", default="gpu")
    a = p.parse_args()
    sys.path.insert(0, str(HERE))
    from bench_speed import ROOT, seed_figure

    rows = seed_rows(line for log in a.logs for line in log.read_text().splitlines())
    if len(rows) < 2:
        raise SystemExit(f"{len(rows)} seed count(s) in {[str(x) for x in a.logs]}: a figure needs 2")
    stem = f"{a.name}_seed_scaling_{a.platform}"
    (ROOT / "benchmarks" / f"{stem}.json").write_text(json.dumps(rows, indent=2))
    seed_figure(rows, ROOT / "docs" / "figures" / f"{stem}.png")
    for r in rows:
        print(f"{r['seeds']:>6} seeds: {r['new_rate']:.3g} seed-iterations/s")


if __name__ == "__main__":
    main()
