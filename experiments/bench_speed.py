"""Old code against new, side by side in one run on one machine: rig rollouts, one GPS
iteration for several seed counts, and (on the CPU) the whole `make pour`.

    python experiments/bench_speed.py --baseline DIR [--batches 10,1024] [--seeds 1]
                                      [--pour] [--repeats 3]
    python experiments/bench_speed.py --baseline-commit 1905018 --pour   # as make benchmark

DIR holds the code to compare with (a checkout of the commit before the change, e.g.
`git worktree add /tmp/base <commit>`; only its gpsjax/ and experiments/pour.py are
used). Each measurement runs in a fresh subprocess with PYTHONPATH set to one tree, so
both trees use the same benchmark code (bench_rig.mjx_row, bench_gps.run) and the same
interpreter. Writes benchmarks/<name>[_<platform>].json and .md (name: --name, default
speed), and with several seed counts docs/figures/<name>_seed_scaling_<platform>.png and
benchmarks/<name>_seed_scaling_<platform>.json (seed-iterations per second against seeds).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
COLUMNS = ["measurement", "old_compile_s", "new_compile_s", "old_run_s", "new_run_s", "speedup",
           "new_rate"]


def _worker(kind: str, arg: int, repeats: int, chunk: int | None = None) -> dict:
    """Runs in the subprocess: one measurement of the gpsjax on PYTHONPATH."""
    sys.path.insert(0, str(HERE))
    import jax

    if kind == "rig":
        import bench_rig

        r = bench_rig.mjx_row(arg, repeats=repeats)
        return {"compile_s": r["compile_s"], "run_s": r["run_s"], "rate": r["physics_steps_per_s"],
                "unit": "physics steps/s"}
    if kind == "gps":
        import bench_gps

        r = bench_gps.run((arg,), parts=False, repeats=repeats, chunk=chunk)[0]
        return {"compile_s": r["compile_s"], "run_s": r["run_s"], "rate": r["seed_iterations_per_s"],
                "unit": "seed-iterations/s", "device": str(jax.devices()[0].device_kind),
                "peak_gb": r.get("peak_gb")}
    raise ValueError(kind)


def _env(tree: Path) -> dict:
    """The environment of a subprocess that imports gpsjax from `tree` (first on the path)."""
    path = os.pathsep.join([str(tree)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])
    return dict(os.environ, PYTHONPATH=path, PYTHONUNBUFFERED="1")


def measure(tree: Path, kind: str, arg: int, repeats: int, timeout: float, chunk: int | None = None) -> dict:
    """One measurement in a fresh subprocess; chunk: a GPS iteration's seeds that many at a
    time (bench_gps --chunk; None: all at once)."""
    env = _env(tree)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", kind, str(arg), str(repeats),
           str(chunk or 0)]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode or not lines:
        raise RuntimeError(f"{kind} {arg} on {tree} failed:\n{p.stdout[-2000:]}\n{p.stderr[-4000:]}")
    return json.loads(lines[-1])


def pour_time(tree: Path, cache: Path | None, timeout: float) -> tuple[float, float, np.ndarray]:
    """(wall seconds, the mean of its iterations' wall_s in results.json, its final errors) of
    `python experiments/pour.py` with the defaults (as `make pour` runs it after the install),
    into a fresh folder; with the compilation cache in `cache` (None: the code's default). The
    final errors (g): the last iteration's on the training fills, then the generalization
    test's, flattened: what the old and the new code must agree on."""
    env = _env(tree)
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, str(tree / "experiments" / "pour.py"), "--out", out, "--no-progress"]
        if cache is not None:
            cmd += ["--cache-dir", str(cache)]
        t0 = time.perf_counter()
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
        wall = time.perf_counter() - t0
        if p.returncode:
            raise RuntimeError(f"pour.py on {tree} failed:\n{p.stderr[-4000:]}")
        results = json.loads((Path(out) / "results.json").read_text())
    rows = results["iterations"]
    walls = [r["wall_s"] for r in rows if r.get("wall_s") is not None]  # (older code: none)
    final = np.concatenate([np.ravel(rows[-1]["errors_g"]),
                            np.ravel(results.get("generalization", {}).get("errors_g", []))])
    return wall, float(np.mean(walls)) if walls else float("nan"), final


def results_note(cold, warm: list, old_cold, old_warm: list) -> str:
    """What the pours' final errors say: the largest |difference| of every run from the new
    code's cold one (the same numbers, or by how much they moved)."""
    ref = cold[2]
    diff = lambda runs: max(float(np.max(np.abs(r[2] - ref))) if r[2].shape == ref.shape else float("inf")
                            for r in runs)
    note = f"The pours' final errors ({ref.size} numbers): new warm against new cold, max |diff| {diff(warm):.3g} g"
    if old_cold is not None:
        note += f"; old against new, max |diff| {diff([old_cold, *old_warm]):.3g} g"
    return note + ". "


def row(name: str, old: dict | None, new: dict) -> dict:
    r = {"measurement": name, "new_compile_s": new["compile_s"], "new_run_s": new["run_s"],
         "new_rate": f"{new['rate']:.3g} {new['unit']}" if "rate" in new else ""}
    if old is not None:
        r.update(old_compile_s=old["compile_s"], old_run_s=old["run_s"],
                 speedup=f"{old['run_s'] / new['run_s']:.2f}x")
    return r


def seed_figure(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = [(r["seeds"], r["new_rate"], r.get("old_rate")) for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label="new")
    olds = [(p[0], p[2]) for p in pts if p[2] is not None]
    if olds:
        ax.plot(*zip(*olds), "s--", label="old")
    ax.set(xscale="log", yscale="log", xlabel="seeds in one program",
           ylabel="seed-iterations / s", title="One GPS iteration, 10 conditions, T = 50")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        import gpsjax  # noqa: F401  (float64)

        chunk = int(sys.argv[5]) if len(sys.argv) > 5 and int(sys.argv[5]) else None
        print(json.dumps(_worker(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), chunk)), flush=True)
        return
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", type=Path, help="the old code's tree (none: new only)")
    p.add_argument("--baseline-commit", help="or a commit of this repository, checked out into a "
                   "temporary worktree (needs git), e.g. 1905018, the commit before the speed work")
    p.add_argument("--batches", default="10,1024", help="rig batch sizes")
    p.add_argument("--seeds", default="1", help="GPS seed counts")
    p.add_argument("--old-seeds", default=None, help="seed counts also run on the old code (default all)")
    p.add_argument("--pour", action="store_true", help="also time the whole pour.py (CPU)")
    p.add_argument("--old-cache", action="store_true",
                   help="with --pour: the old code has --cache-dir too (after 2026-12-15): time it "
                        "cold and warm in its own empty cache folder")
    p.add_argument("--pour-rounds", type=int, default=1,
                   help="with --pour: warm runs of each tree, alternating old and new (the median)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--chunk", type=int, default=None,
                   help="GPS seed counts above CHUNK run CHUNK seeds at a time (gpsjax.sharding.over_seeds; "
                        "new tree only)")
    p.add_argument("--timeout", type=float, default=1800.0, help="seconds per measurement")
    p.add_argument("--note", default="")
    p.add_argument("--name", default="speed", help="benchmarks/<name>[_<platform>].{json,md}")
    a = p.parse_args()
    sys.path.insert(0, str(HERE))
    from bench_common import chunk_error  # (jax is imported, its backend not started)

    if chunk_error(a.seeds, a.chunk):
        p.error(chunk_error(a.seeds, a.chunk))
    trees = {"new": ROOT}
    worktree = None
    if a.baseline_commit:
        worktree = a.baseline = Path(tempfile.mkdtemp(prefix="gpsjax_base_")) / "tree"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(a.baseline),
                        a.baseline_commit], check=True, capture_output=True)
    try:
        if a.baseline is not None:
            if not (a.baseline / "gpsjax").is_dir():
                p.error(f"--baseline {a.baseline}: holds no gpsjax/ package")
            trees["old"] = a.baseline.resolve()
        compare(a, trees)
    finally:  # the checkout of the old commit goes, and git forgets it
        if worktree is not None:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(worktree)],
                           capture_output=True)
            shutil.rmtree(worktree.parent, ignore_errors=True)


def compare(a, trees: dict) -> None:
    """The measurements of main's arguments a on trees {"new": ..., "old": ...}; writes the
    table (and the seed figure)."""
    old_seeds = None if a.old_seeds is None else {int(s) for s in a.old_seeds.split(",") if s}
    rows, seed_rows = [], []

    def both(kind, arg, old_too=True):
        got = {}
        chunk = a.chunk if kind == "gps" and a.chunk and arg > a.chunk else None
        for name, tree in trees.items():
            if name == "old" and (not old_too or chunk):
                continue
            got[name] = measure(tree, kind, arg, a.repeats, a.timeout, chunk)
            print(kind, arg, name, got[name], flush=True)
        return got.get("old"), got["new"]

    device = None
    for B in (int(b) for b in a.batches.split(",") if b):
        old, new = both("rig", B)
        rows.append(row(f"rig rollouts, batch {B} (2,500 physics steps each)", old, new))
    for K in (int(s) for s in a.seeds.split(",") if s):
        old, new = both("gps", K, old_seeds is None or K in old_seeds)
        device = new.get("device")
        chunked = f", {a.chunk} at a time" if a.chunk and K > a.chunk else ""
        rows.append(row(f"one GPS iteration, {K} seed{'s' * (K > 1)}{chunked}", old, new))
        seed_rows.append({"seeds": K, "new_rate": new["rate"], "old_rate": old and old["rate"]})
        if K >= 1024:
            rows[-1]["measurement"] += f" (x 40 iterations: {40 * new['run_s']:.0f} s)"
    if a.pour:
        cache = Path(tempfile.mkdtemp(prefix="gpsjax_cache_"))
        # the old code gets its own empty cache folder too: code that has a persistent cache would
        # otherwise read the user's (~/.cache/gpsjax/jax), warm from earlier runs; code that has
        # none has no --cache-dir option, so it is passed only with --old-cache
        old_cache = Path(tempfile.mkdtemp(prefix="gpsjax_cache_old_")) if a.old_cache else None
        has_old = "old" in trees
        cold = pour_time(ROOT, cache, a.timeout)
        old_cold = pour_time(trees["old"], old_cache, a.timeout) if has_old else None
        print("pour cold: new", cold[:2], "old", old_cold and old_cold[:2], flush=True)
        # warm runs alternate old and new, so that the machine's drift (25 % within an hour
        # here) falls on both alike; each side's median
        warm, old_warm = [], []
        for _ in range(a.pour_rounds):
            if has_old:
                old_warm.append(pour_time(trees["old"], old_cache, a.timeout) if old_cache else old_cold)
            warm.append(pour_time(ROOT, cache, a.timeout))
            print("pour warm: new", warm[-1][:2], "old", old_warm[-1][:2] if old_warm else None, flush=True)
        med = lambda runs, k: float(np.median([r[k] for r in runs])) if runs else None
        spread = lambda runs, k: f"{min(r[k] for r in runs):.2f}-{max(r[k] for r in runs):.2f} s"
        n = a.pour_rounds
        # (old code without a cache option: its cold run stands for its warm ones)
        alt = "alternating old and new, " if has_old and old_cache else ""
        ratio = lambda o, n: f"{o / n:.2f}x" if o is not None and np.isfinite(o) else ""
        for k, what in ((0, "python experiments/pour.py (make pour after the install)"),
                        (1, "one GPS iteration inside it (the mean of its 40 iterations' wall_s)")):
            new_c, old_c = cold[k], old_cold[k] if old_cold else None
            rows.append({"measurement": f"{what}, cold compilation cache", "new_run_s": new_c,
                         "old_run_s": old_c, "speedup": ratio(old_c, new_c)})
            w, ow = med(warm, k), med(old_warm, k)
            runs = (f"the median of {n} runs, {alt}new {spread(warm, k)}"
                    + (f", old {spread(old_warm, k)}" if old_warm else "") if n > 1 else "second run")
            rows.append({"measurement": f"the same, warm compilation cache ({runs})", "new_run_s": w,
                         "old_run_s": ow, "speedup": ratio(ow, w)})

        a.note = results_note(cold, warm, old_cold, old_warm) + a.note

    sys.path.insert(0, str(HERE))
    import jax
    from bench_common import write

    plat = jax.devices()[0].platform
    old_name = f"commit {a.baseline_commit}" if a.baseline_commit else trees.get("old")
    note = (f"old = {old_name}, new = this tree; every number from a fresh subprocess. "
            if "old" in trees else "") + (f"Device: {device}. " if device else "") + a.note
    print(write(a.name, rows, COLUMNS, f"Old code against new ({plat})",
                suffix="" if plat == "cpu" else f"_{plat}", note=note))
    if len(seed_rows) > 1:
        seed_figure(seed_rows, ROOT / "docs" / "figures" / f"{a.name}_seed_scaling_{plat}.png")
        (ROOT / "benchmarks" / f"{a.name}_seed_scaling_{plat}.json").write_text(json.dumps(seed_rows, indent=2))


if __name__ == "__main__":
    main()
