"""Where one GPS iteration's device time goes, by the line of source that made each kernel.

    python experiments/bench_profile.py [--seeds 1024] [--top 30] [--kernels] [--set gps.FIELD=VALUE ...]

Traces the jitted, vmapped iteration (on the init state of K seeds, as bench_gps) with
jax.profiler, sums the device's kernel time by the source line in each kernel's HLO
metadata (from the compiled program's text: a fusion's line is its root's), and by file;
with --kernels also by HLO instruction, which tells one fusion from another on the same line.
A GPU's trace holds one event per kernel; the CPU's holds none (XLA:CPU runs the program
as one event), so on the CPU only the program's total is reported. For the per-kernel view
run it with XLA_FLAGS=--xla_gpu_enable_command_buffer= (no CUDA graphs: a graph's kernels
can be hidden from the trace). --set changes the algorithm's settings as bench_gps's does. Writes
benchmarks/<name>[_<platform>].json and .md (default gps_profile; BENCHMARKS.md, "GPS iteration").
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import tempfile

import gpsjax  # noqa: F401
import jax

import bench_gps
from bench_common import machine, write

COLUMNS = ["where", "kernels", "device_ms", "share"]
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?metadata=\{([^}]*)\}")
_ROW = re.compile(r'^(\d+) (?:"(.*)"|\{(.*)\})$')
_FIELD = re.compile(r'(\w+)=("[^"]*"|\S+)')


def _tables(hlo_text: str) -> dict[str, dict[int, object]]:
    """The text's FileNames, FunctionNames, FileLocations and StackFrames tables."""
    tables, cur = {}, None
    for line in hlo_text.splitlines():
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            cur = tables.setdefault(line, {})
            continue
        m = _ROW.match(line) if cur is not None else None
        if not m:
            cur = None if not line.strip() else cur
            continue
        cur[int(m.group(1))] = m.group(2) if m.group(2) is not None else {
            k: v.strip('"') for k, v in _FIELD.findall(m.group(3))}
    return tables


def _short(path: str) -> str:
    for root in ("gpsjax/", "flax/", "optax/", "mujoco/", "jax/"):
        if root in path:
            return root + path.split(root, 1)[1]
    return path


def source_lines(hlo_text: str) -> dict[str, str]:
    """Instruction name -> "file:line (function)" of the innermost frame of its metadata's
    stack (the file's path from gpsjax/, flax/, optax/, mujoco/ or jax/ on; "?" without
    one), for every instruction of the compiled program's HLO text."""
    t = _tables(hlo_text)
    files, funcs = t.get("FileNames", {}), t.get("FunctionNames", {})
    locs, frames = t.get("FileLocations", {}), t.get("StackFrames", {})
    out = {}
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if not m:
            continue
        meta = dict(_FIELD.findall(m.group(2)))
        frame = frames.get(int(meta.get("stack_frame_id", "0")))
        loc = locs.get(int(frame["file_location_id"])) if frame else None
        out[m.group(1)] = "?" if loc is None else (
            f"{_short(files.get(int(loc['file_name_id']), '?'))}:{loc['line']} "
            f"({funcs.get(int(loc['function_name_id']), '?')})")
    return out


def device_events(trace_dir: str) -> tuple[list[dict], dict[str, float]]:
    """The complete ('X') kernel events of the trace's device processes (those not named
    /host), and the milliseconds of every device line (thread) by name, to show what was
    kept. A GPU's device process holds the kernels on its "Stream #..." lines and, derived
    from them, lines such as "XLA Ops" and "XLA Modules" that cover the same time again:
    only the stream lines are kept where there are any."""
    f = glob.glob(f"{trace_dir}/**/*.trace.json.gz", recursive=True)[0]
    ev = json.load(gzip.open(f))
    ev = ev["traceEvents"] if isinstance(ev, dict) else ev
    meta = lambda kind: {(e["pid"], e.get("tid")): e["args"]["name"] for e in ev
                         if e.get("ph") == "M" and e.get("name") == kind}
    procs = {p: n for (p, _), n in meta("process_name").items()}
    device = {p for p, n in procs.items() if "/host" not in n.lower()}
    threads = {k: n for k, n in meta("thread_name").items() if k[0] in device}
    kernels = [e for e in ev if e.get("ph") == "X" and e.get("pid") in device]
    lines = collections.Counter()
    for e in kernels:
        lines[f"{procs[e['pid']]} / {threads.get((e['pid'], e.get('tid')), e.get('tid'))}"] += e.get("dur", 0) / 1e3
    streams = {k for k, n in threads.items() if n.lower().startswith("stream")}
    if streams:
        kernels = [e for e in kernels if (e["pid"], e.get("tid")) in streams]
    return kernels, dict(lines)


def summarize(events: list[dict], where: dict[str, str], top: int, kernels: bool = False) -> list[dict]:
    """Device time by source line and by file, the largest first (top of each); with kernels,
    also by HLO instruction ("name: line", the kernel a fusion or library call became)."""
    total = sum(e.get("dur", 0) for e in events) or 1.0
    line = lambda name: where.get(name, where.get(name.split(".")[0], "? (" + name[:40] + ")"))
    keys = [line, lambda name: line(name).split(":", 1)[0] + " (whole file)"]
    rows = []
    for key in keys + ([lambda name: f"{name}: {line(name)}"] if kernels else []):
        dur, n = collections.Counter(), collections.Counter()
        for e in events:
            name = (e.get("args", {}).get("hlo_op") or e["name"]).lstrip("%")
            w = key(name)
            dur[w] += e.get("dur", 0)
            n[w] += 1
        rows += [{"where": w, "kernels": n[w], "device_ms": d / 1e3, "share": f"{d / total:.1%}"}
                 for w, d in dur.most_common(top)]
    return rows


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=1024)
    p.add_argument("--top", type=int, default=30)
    p.add_argument("--set", action="append", default=[], help="gps.FIELD=VALUE or rig.dtype=VALUE (repeatable), as bench_gps's")
    p.add_argument("--name", default="gps_profile", help="benchmarks/<name>[_<platform>].{json,md}")
    p.add_argument("--kernels", action="store_true",
                   help="also the top kernels by HLO instruction (e.g. one fusion's share across its calls)")
    a = p.parse_args()
    try:
        rig_cfg, cfg = bench_gps.configs_of(a.set)
    except ValueError as e:
        p.error(str(e))
    g = bench_gps._gps(cfg, None, rig_cfg)
    states = jax.jit(jax.vmap(g.init))(jax.random.split(jax.random.PRNGKey(0), a.seeds))
    it = jax.jit(jax.vmap(g.iteration))
    compiled = it.lower(states).compile()
    where = source_lines(compiled.as_text())
    jax.block_until_ready(compiled(states))
    d = tempfile.mkdtemp()
    with jax.profiler.trace(d, create_perfetto_trace=True):
        jax.block_until_ready(compiled(states))
    events, lines = device_events(d)
    for line, ms in sorted(lines.items(), key=lambda kv: -kv[1]):
        print(f"device line {line}: {ms:.1f} ms")
    rows = summarize(events, where, a.top, kernels=a.kernels)
    total = sum(e.get("dur", 0) for e in events) / 1e3
    plat = jax.devices()[0].platform
    settings = f", {' '.join(a.set)}" if a.set else ""
    print(write(a.name, rows, COLUMNS, f"One GPS iteration's device time by source line, "
                f"{a.seeds} seeds{settings} ({plat})", suffix="" if plat == "cpu" else f"_{plat}",
                note=f"{len(events)} device events, {total:.1f} ms of kernel time in all; "
                     f"{len(where)} HLO instructions with metadata."))
    print(machine())


if __name__ == "__main__":
    main()
