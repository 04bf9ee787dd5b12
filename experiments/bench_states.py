"""One GPS iteration's time on the states of a run: the init state against the state after N
iterations, and the init state with one field of the later state swapped in.

    python experiments/bench_states.py [--iterations 30] [--repeats 5] [--fields]

The same compiled program (the defaults, 1 seed, as `make pour` builds it) runs on each state
in one process, the init state and the later one alternating, so the machine's drift falls on
both. bench_gps.py times the init state only; a run's later iterations can take longer, and
--fields shows which of the state's fields carry it. Writes benchmarks/gps_states.{json,md}.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax

from bench_common import write
from gpsjax.config import RigConfig, TaskConfig
from gpsjax.experiment.loop import seed_keys
from gpsjax.experiment.programs import build_programs
from gpsjax.gps import GPSConfig

COLUMNS = ["state", "run_s", "runs_s"]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--iterations", type=int, default=30, help="N: the later state's iteration")
    p.add_argument("--repeats", type=int, default=5, help="timed calls per state and round")
    p.add_argument("--rounds", type=int, default=2, help="rounds alternating the two states")
    p.add_argument("--fields", action="store_true", help="also swap each field in alone")
    a = p.parse_args()
    progs = build_programs(RigConfig(), TaskConfig(), GPSConfig(), 1)
    first = jax.block_until_ready(progs.init(seed_keys(0, 1)))
    later = first
    for _ in range(a.iterations):
        later = progs.iteration(later)[0]
    jax.block_until_ready(later)

    def runs(state) -> list[float]:
        out = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(progs.iteration(state))
            out.append(time.perf_counter() - t0)
        return out

    times = {"init": [], f"after {a.iterations} iterations": []}
    for _ in range(a.rounds):
        times["init"] += runs(first)
        times[f"after {a.iterations} iterations"] += runs(later)
    if a.fields:
        for f in first.__dataclass_fields__:
            times[f"init, {f} from iteration {a.iterations}"] = runs(first.replace(**{f: getattr(later, f)}))
    rows = [{"state": k, "run_s": statistics.median(v), "runs_s": " ".join(f"{t:.2f}" for t in v)}
            for k, v in times.items()]
    for r in rows:
        print(r, flush=True)
    print(write("gps_states", rows, COLUMNS, "One GPS iteration on the states of a run (cpu)",
                note="The defaults, 1 seed, one compiled program; run_s is the median of runs_s."))


if __name__ == "__main__":
    main()
