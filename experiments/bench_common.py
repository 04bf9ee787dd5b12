"""Shared pieces of the benchmark modules: timing, the machine's description, writing rows."""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import jax

BENCH_DIR = Path(__file__).resolve().parent.parent / "benchmarks"


def machine() -> str:
    dev = jax.devices()[0]
    if dev.platform == "cpu":
        # the load says whether the cores were shared while this ran
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        return (f"CPU: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                f"1-min load average {load:.1f} when written, its own threads included (jax {jax.__version__})")
    return f"{dev.platform.upper()}: {dev.device_kind} (jax {jax.__version__})"


def timed(fn, *args, repeats: int = 5):
    """(output, compile_s, run_s): run_s is the median of `repeats` calls after the first;
    compile_s is the first call (compile + run) minus run_s."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    run = statistics.median(runs)
    return out, max(first - run, 0.0), run


def time_call(fn, *args, repeats: int = 5):
    """(compile_s, run_s) of fn(*args), as in :func:`timed`."""
    return timed(fn, *args, repeats=repeats)[1:]


def markdown_table(rows: list[dict], columns: list[str]) -> str:
    out = ["| " + " | ".join(columns) + " |", "|" + "---:|" * len(columns)]
    for r in rows:
        cells = []
        for c in columns:
            v = r.get(c, "")
            cells.append(f"{v:.4g}" if isinstance(v, float) else str(v))
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def write(name: str, rows: list[dict], columns: list[str], title: str, suffix: str = "",
          note: str = "") -> str:
    """Write benchmarks/<name><suffix>.json and .md (with the command that made them and an
    optional note under the table's title); return the Markdown."""
    BENCH_DIR.mkdir(exist_ok=True)
    m = machine()
    args = [a for i, a in enumerate(sys.argv[1:])
            if a != "--note" and sys.argv[i] != "--note" and not a.startswith("--note=")]
    cmd = "python " + " ".join(["experiments/" + Path(sys.argv[0]).name, *args])
    (BENCH_DIR / f"{name}{suffix}.json").write_text(
        json.dumps({"machine": m, "command": cmd, "note": note, "rows": rows}, indent=2))
    note = f" {note}" if note else ""
    md = f"### {title}\n\nMachine: {m}. `{cmd}`.{note}\n\n{markdown_table(rows, columns)}\n"
    (BENCH_DIR / f"{name}{suffix}.md").write_text(md)
    return md


def chunk_error(seeds: str, chunk: int | None) -> str | None:
    """The usage error of --chunk against the comma-separated seed counts (None if fine):
    the chunk must divide every count above it (gpsjax.sharding.over_seeds; the counts at
    or below it run all at once)."""
    bad = [K for K in (int(s) for s in seeds.split(",") if s) if chunk and K > chunk and K % chunk]
    return f"--chunk {chunk}: must divide the seed counts above it, not {bad}" if bad else None


def parse_unrolls(text: str) -> tuple[tuple[int, int] | None, ...]:
    """'1x1,5x1,default' -> ((1, 1), (5, 1), None): Rig.unroll values, None for make_rig's
    default; a bad entry raises ValueError naming it."""
    out = []
    for item in text.split(","):
        parts = item.strip().split("x")
        if parts == ["default"]:
            out.append(None)
        elif len(parts) != 2 or not all(p.isdigit() and int(p) >= 1 for p in parts):
            raise ValueError(f"--unroll entry {item!r}: must be SUBSTEPSxSAMPLES, e.g. 5x1, or 'default'")
        else:
            out.append((int(parts[0]), int(parts[1])))
    return tuple(out)
