"""The test suite's time, old code against new, and where each file's time goes.

    python experiments/bench_suite.py [--baseline-commit REV] [--rounds 2] [--workers 2] [--tests PATHS]

Each run is `make test`'s command (`python -m pytest -q -n W --dist loadgroup tests`) on a
fresh copy of a tree without a compilation cache: this working tree's files (`git ls-files`,
uncommitted changes included), and with --baseline-commit that commit's (`git worktree`).
PYTHONPATH starts at the copy, so every process of the run (the workers, the CLI children,
the notebook kernels) imports the copy's gpsjax. The pytest plugin experiments/suite_profile.py
writes each test's wall time and JAX's trace, lowering and compile seconds in its process.
The rounds alternate the trees' order: this 2-core machine's speed drifts by 10-25 % within an
hour, so compare the trees within a round. CPU seconds are the pytest process's and every
child's it waited for (user + system).

Prints and writes benchmarks/suite.{json,md} (a row per run) and benchmarks/suite_files.{json,md}
(a row per test file: the mean over the rounds of its wall time and its in-process trace,
lowering and compile seconds); with --tests-json FILE also every run's rows by test (the
plugin's, with the names of the compiles over a second).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from bench_common import write  # noqa: E402
from bench_speed import _env  # noqa: E402

COLUMNS = ["wall_s", "trace_s", "lower_s", "compile_s", "cache_load_s", "compiles"]  # suite_profile's
FILE_COLUMNS = ("wall_s", "trace_s", "lower_s", "compile_s")  # those in the table by file


def copy_tree(src: Path, dst: Path) -> Path:
    """dst with src's tracked and untracked, not ignored, files (no caches, no venv)."""
    files = subprocess.run(["git", "-C", str(src), "ls-files", "-z", "-co", "--exclude-standard"],
                           check=True, capture_output=True).stdout.decode().split("\0")
    for name in filter(None, files):
        if (src / name).is_file():
            (dst / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src / name, dst / name)
    return dst


def run_suite(tree: Path, workers: int, timeout: float, tests: list[str]) -> dict:
    """One cold run of the suite in tree -> {wall_s, cpu_s, returncode, summary, tests: [the
    plugin's rows]}."""
    shutil.rmtree(tree / ".jax_cache", ignore_errors=True)
    profile = Path(tempfile.mkdtemp(prefix="gpsjax_suite_"))
    plugin = profile / "plugin"  # (only the plugin on the path, not every script here)
    plugin.mkdir()
    shutil.copy2(HERE / "suite_profile.py", plugin)
    env = _env(tree)
    env.update(GPSJAX_SUITE_PROFILE=str(profile), JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([env["PYTHONPATH"], str(plugin)]))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-n", str(workers), "--dist", "loadgroup",
                        "-p", "suite_profile", *tests], cwd=tree, env=env, capture_output=True, text=True,
                       timeout=timeout)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    summary = [ln for ln in p.stdout.splitlines() if " in " in ln and ("passed" in ln or "failed" in ln)]
    rows = [json.loads(ln) for f in sorted(profile.glob("*.jsonl")) for ln in f.read_text().splitlines()]
    shutil.rmtree(profile, ignore_errors=True)
    if p.returncode:  # what failed, with pytest's report of it
        print(f"the suite failed in {tree}:\n{p.stdout[-6000:]}\n{p.stderr[-2000:]}", file=sys.stderr, flush=True)
    return {"wall_s": wall, "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
            "returncode": p.returncode, "summary": summary[-1] if summary else p.stdout[-300:], "tests": rows}


def by_file(rows: list[dict]) -> dict:
    """{test file: {column: sum over its tests}} of suite_profile's rows (absent columns 0)."""
    out: dict = defaultdict(lambda: dict.fromkeys(COLUMNS, 0.0))
    for r in rows:
        f = out[r["test"].split("::")[0]]
        for c in COLUMNS:
            f[c] += r.get(c, 0.0)
    return dict(out)


def mean_by_file(runs: list[dict]) -> dict:
    """{file: {column: mean over runs of by_file}}; a file absent from a run counts 0 there."""
    per_run = [by_file(r["tests"]) for r in runs]
    files = sorted({f for p in per_run for f in p})
    zero = dict.fromkeys(COLUMNS, 0.0)
    return {f: {c: sum(p.get(f, zero)[c] for p in per_run) / len(per_run) for c in COLUMNS} for f in files}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--baseline-commit", help="also run this commit's suite (a temporary git worktree)")
    p.add_argument("--rounds", type=int, default=1, help="runs of each tree, their order alternating")
    p.add_argument("--workers", type=int, default=2, help="pytest-xdist workers (make test: 2)")
    p.add_argument("--timeout", type=float, default=3600.0, help="seconds a run may take")
    p.add_argument("--tests", default="tests", help="what pytest runs, space-separated (default: the suite)")
    p.add_argument("--name", default="suite", help="benchmarks/<name>.{json,md}")
    p.add_argument("--tests-json", type=Path, help="also write every run's rows by test here")
    a = p.parse_args(argv)
    if a.rounds < 1 or a.workers < 1:
        p.error(f"--rounds {a.rounds} and --workers {a.workers} must be at least 1")
    tmp = Path(tempfile.mkdtemp(prefix="gpsjax_bench_suite_"))
    trees = {"new": copy_tree(ROOT, tmp / "new")}
    try:
        if a.baseline_commit:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tmp / "old"),
                            a.baseline_commit], check=True, capture_output=True)
            trees["old"] = tmp / "old"
        runs = defaultdict(list)
        order = list(trees)
        for k in range(a.rounds):
            for name in (order if k % 2 == 0 else order[::-1]):
                r = run_suite(trees[name], a.workers, a.timeout, a.tests.split())
                runs[name].append(r)
                print(f"round {k + 1} {name}: {r['wall_s']:.0f} s wall, {r['cpu_s']:.0f} CPU-s, {r['summary']}",
                      flush=True)
        if a.tests_json:
            a.tests_json.write_text(json.dumps({name: [r["tests"] for r in rs] for name, rs in runs.items()}))
        report(a, runs)
    finally:
        if "old" in trees:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tmp / "old")],
                           capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)


def report(a, runs: dict) -> None:
    rows = [{"run": f"{name} {k + 1}", "wall_s": r["wall_s"], "cpu_s": r["cpu_s"], "result": r["summary"]}
            for name, rs in runs.items() for k, r in enumerate(rs)]
    against = f": {a.baseline_commit} (old) against this tree (new)" if a.baseline_commit else ""
    print(write(a.name, rows, ["run", "wall_s", "cpu_s", "result"], f"The test suite, cold cache{against}",
                note="In round order; CPU seconds of every process of the run."))
    files = {name: mean_by_file(rs) for name, rs in runs.items()}
    zero = dict.fromkeys(COLUMNS, 0.0)
    columns = ["file"] + [f"{n} {c}" for n in runs for c in FILE_COLUMNS]
    rows = [{"file": f, **{f"{n} {c}": files[n].get(f, zero)[c] for n in runs for c in FILE_COLUMNS}}
            for f in sorted(files["new"], key=lambda f: -files["new"][f]["wall_s"])]
    print(write(f"{a.name}_files", rows, columns, f"The test suite by file{against}",
                note=f"The mean of {a.rounds} round(s): each file's wall seconds in its worker, and the "
                     "trace, lowering and compile seconds in that process (its subprocesses' count in its "
                     "wall only)."))
    if any(r["returncode"] for rs in runs.values() for r in rs):
        sys.exit("a run of the suite failed: see its result above")


if __name__ == "__main__":
    main()
