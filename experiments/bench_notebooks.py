"""How long the notebooks take on their small (CI) settings, with a cold and a warm compile cache.

    python experiments/bench_notebooks.py [--quick]

Each notebook runs in a fresh kernel (notebooks/notebook_utils.execute_notebook) with
GPSJAX_NB_SMALL=1, first with an empty persistent compilation cache (everything
compiles: "cold"), then again with the cache that run filled ("warm": the programs
are loaded, not compiled). cold - warm is about the compile time; warm is kernel
start, imports, cache loads and the computation itself. Per-cell times say where
the time goes. --quick: the warm runs only (reusing the repo's .jax_cache), and 03
only.

Writes benchmarks/notebooks.json and benchmarks/notebooks.md.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
import platform
import sys
import tempfile
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "notebooks"))

import notebook_utils as nbu  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = ("01_rig.ipynb", "02_gps_walkthrough.ipynb", "03_results.ipynb")


def _cell_seconds(nb) -> list[tuple[float, str]]:
    out = []
    for c in nb.cells:
        m = c.metadata.get("execution", {})
        a, b = m.get("iopub.execute_input"), m.get("shell.execute_reply")
        if c.cell_type == "code" and a and b:
            f = lambda s: dt.datetime.fromisoformat(s.replace("Z", "+00:00"))
            lines = [ln for ln in c.source.splitlines() if ln.strip() and ln[0] not in "%#"]
            out.append(((f(b) - f(a)).total_seconds(), (lines or [""])[0][:50]))
    return out


def _fake_results(path: Path) -> None:
    """A small results.json of gpsjax.experiment's schema for 03 (made-up numbers)."""
    rows = [{"iteration": i, "errors_g": [30.0 / i, -20.0 / i, 10.0 / i], "mean_abs_error_g": 20.0 / i,
             "max_abs_error_g": 30.0 / i, "std_error_g": 20.0 / i, "cost": 100.0 / i, "wall_s": 0.1}
            for i in range(1, 6)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({
        "config": {"task": {"num_conditions": 3, "horizon": 10, "history": 4}, "gps": {"history": 4}},
        "fills_g": [200.0, 300.0, 400.0], "iterations": rows, "converged_iteration": 3,
        "timing": {}, "device": "cpu", "versions": {}, "generalization": None}))


def sources_digest() -> str:
    """md5 of the package's sources: a warm run only hits the cache if they did not change."""
    h = hashlib.md5()
    for f in sorted((REPO / "gpsjax").rglob("*.py")):
        h.update(f.read_bytes())
    return h.hexdigest()


def run(quick: bool = False) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        results = tmp / "run" / "results.json"
        _fake_results(results)
        cache = REPO / ".jax_cache" if quick else tmp / "jax_cache"
        env = {nbu.SMALL_ENV: "1", "JAX_COMPILATION_CACHE_DIR": str(cache),
               "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5", "GPSJAX_RESULTS": str(results)}
        for name in NOTEBOOKS[2:] if quick else NOTEBOOKS:
            row = {"notebook": name}
            before = sources_digest()
            for phase in ("warm",) if quick else ("cold", "warm"):
                cwd = tmp / f"{name}.{phase}"
                cwd.mkdir()
                nb, wall = nbu.execute_notebook(REPO / "notebooks" / name, cwd, env=env)
                row[f"{phase}_s"] = round(wall, 1)
                cells = sorted(_cell_seconds(nb), reverse=True)[:2]
                row[f"{phase}_slowest_cells"] = [f"{s:.1f} s: {src}" for s, src in cells]
            if not quick:
                row["compile_s"] = round(row["cold_s"] - row["warm_s"], 1)
            if sources_digest() != before:
                row["note"] = "gpsjax's sources changed during the runs: the warm run may have recompiled"
            rows.append(row)
            print(row, flush=True)
    return rows


def machine() -> dict:
    return {"processor": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
            "devices": [str(d) for d in jax.devices()], "python": sys.version.split()[0],
            "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None}


def markdown(rows: list[dict], mach: dict) -> str:
    lines = ["## Notebooks (small CI settings, GPSJAX_NB_SMALL=1)", "",
             f"Machine: {mach['processor']}, {mach['cpu_count']} cores, {', '.join(mach['devices'])}; "
             f"load average at the end {mach['load_average']} (other jobs share the cores).", "",
             "| notebook | cold cache (s) | warm cache (s) | compile (cold - warm, s) | slowest cells, cold |",
             "|---|---:|---:|---:|---|"]
    for r in rows:
        lines.append(f"| {r['notebook']} | {r.get('cold_s', '')} | {r['warm_s']} | {r.get('compile_s', '')} | "
                     f"{'; '.join(r.get('cold_slowest_cells', r['warm_slowest_cells']))}"
                     f"{' (' + r['note'] + ')' if 'note' in r else ''} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    quick = "--quick" in sys.argv[1:]
    rows = run(quick=quick)
    mach = machine()
    md = markdown(rows, mach)
    print(md)
    out = REPO / "benchmarks"
    out.mkdir(exist_ok=True)
    (out / "notebooks.json").write_text(json.dumps({"rows": rows, "machine": mach, "quick": quick}, indent=1))
    (out / "notebooks.md").write_text(md)
