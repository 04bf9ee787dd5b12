"""pour.py's run with --many-seeds, without its command line: for a GPU machine that has JAX
and MuJoCo but not typer's dependencies (pydantic). No figures, no generalization test, no
compilation cache; prints the run's wall time and its compile and iteration times.

    python experiments/run_many_seeds.py OUT [--seeds 1024] [--iterations 40] [--checkpoint-every 1]
                                         [--set KEY=VALUE ...]
"""

import argparse
import json
import time

t0 = time.perf_counter()
import gpsjax  # noqa: E402,F401
from gpsjax.config import RigConfig, TaskConfig  # noqa: E402
from gpsjax.experiment import run_experiment  # noqa: E402
from gpsjax.experiment.configs import MANY_SEEDS, apply_overrides  # noqa: E402
from gpsjax.gps import GPSConfig  # noqa: E402
from gpsjax.experiment.cli import script_start  # noqa: E402


def main():
    script_start()  # the collector and the compilation cache, as pour.py's
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out")
    p.add_argument("--seeds", type=int, default=1024)
    p.add_argument("--iterations", type=int, default=40)
    p.add_argument("--checkpoint-every", type=int, default=1, help="as pour.py's")
    p.add_argument("--set", action="append", default=[], help="as pour.py's --set, after --many-seeds'")
    a = p.parse_args()
    rig, task, gps = apply_overrides(RigConfig(), TaskConfig(), GPSConfig(), list(MANY_SEEDS) + a.set)
    res = run_experiment(rig, task, gps, iterations=a.iterations, seeds=a.seeds, out=a.out, eval_fills=0,
                         progress=False, figures=False, checkpoint_every=a.checkpoint_every)
    print(f"wall in all {time.perf_counter() - t0:.1f} s; timing {json.dumps(res['timing'])}")


if __name__ == "__main__":
    main()
