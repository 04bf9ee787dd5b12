"""A quick screen of configurations on the default rig: SEEDS seeds x ITERS iterations each.

    python experiments/screen.py SEEDS ITERS OUT.json CFG [CFG ...]

Each CFG is a ';'-joined list of pour.py --set overrides ('' for the defaults), e.g.
'gps.sample_held=true;gps.exact_history=true'. Every 5 iterations it prints the held
policy's mean |error| on the run's fixed eval draws (mean over seeds, and the median), its
90th percentile, the fraction within 10 g, how many seeds have every draw within 10 g, the
candidates' mean, and the fractions of steps kept and of conditions improved over the last
5; at the end a summary line with a 95 % interval over seeds. OUT.json keeps every
iteration's numbers per CFG (a CFG already there with ITERS iterations is skipped). A screen
is for choosing what to run in full (pour.py --seeds 10), not a result by itself.
"""
import sys, time, json, os

import numpy as np

import gpsjax  # noqa: F401  (float64)
from gpsjax import experiment as E
from gpsjax.config import RigConfig, TaskConfig
from gpsjax.gps import GPSConfig


def main(argv):
    seeds, iters, outp = int(argv[0]), int(argv[1]), argv[2]
    res = json.load(open(outp)) if os.path.exists(outp) else {}
    for cfgs in argv[3:]:
        sets = [s for s in cfgs.split(";") if s]
        name = cfgs or "defaults"
        if name in res and len(res[name]["mean"]) >= iters:
            continue
        rc, tc, gc = E.apply_overrides(RigConfig(), TaskConfig(), GPSConfig(), sets)
        t0 = time.perf_counter()
        progs = E.build_programs(rc, tc, gc, seeds)
        comp = time.perf_counter() - t0
        state = progs.init(E.seed_keys(0, seeds))
        rows = {"mean": [], "p90": [], "within": [], "conv": [], "improved": [], "accepted": [], "cand_mean": []}
        t0 = time.perf_counter()
        for i in range(1, iters + 1):
            state, m = progs.iteration(state)
            ev = np.abs(np.asarray(m["eval_errors_g"]))
            cand = np.abs(np.asarray(m["candidate_eval_errors_g"]))
            rows["mean"].append(ev.mean((1, 2)).tolist())
            rows["cand_mean"].append(cand.mean((1, 2)).tolist())
            rows["p90"].append(np.quantile(ev.reshape(seeds, -1), 0.9, axis=1).tolist())
            rows["within"].append((ev <= 10).mean((1, 2)).tolist())
            rows["conv"].append((ev <= 10).all((1, 2)).tolist())
            rows["improved"].append(np.mean(np.asarray(m["actual_improvement"]) > 0, axis=1).tolist())
            rows["accepted"].append(np.asarray(m["accepted"]).astype(float).tolist())
            if i % 5 == 0 or i == iters:
                mm = np.asarray(rows["mean"][-1])
                print(f"{name} it {i}: mean {np.nanmean(mm):.2f} (med {np.nanmedian(mm):.2f}) p90 {np.nanmean(rows['p90'][-1]):.2f} "
                      f"within {np.mean(rows['within'][-1]):.2f} conv {int(np.sum(rows['conv'][-1]))}/{seeds} "
                      f"cand {np.nanmean(rows['cand_mean'][-1]):.2f} acc {np.mean(np.asarray(rows['accepted'])[-5:]):.2f} "
                      f"impr {np.mean(np.asarray(rows['improved'])[-5:]):.2f} [{time.perf_counter()-t0:.0f}s]", flush=True)
        rows["compile_s"], rows["run_s"] = comp, time.perf_counter() - t0
        res[name] = rows
        json.dump(res, open(outp + ".tmp", "w")); os.replace(outp + ".tmp", outp)
        m = np.asarray(rows["mean"][-1]); half = 1.96 * np.nanstd(m) / np.sqrt(seeds)
        print(f"SUMMARY {name}: final mean {np.nanmean(m):.2f} +- {half:.2f} p90 {np.nanmean(rows['p90'][-1]):.2f} "
              f"within {np.mean(rows['within'][-1]):.2f} conv {int(np.sum(rows['conv'][-1]))}/{seeds} "
              f"compile {comp:.0f}s run {rows['run_s']:.0f}s", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
