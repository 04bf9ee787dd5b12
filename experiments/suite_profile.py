"""pytest plugin of experiments/bench_suite.py: one JSON line per test, in this process.

    python -m pytest -p suite_profile ...   (experiments/ on PYTHONPATH, GPSJAX_SUITE_PROFILE=DIR)

Each line of DIR/<worker>.jsonl: {"test": nodeid, "wall_s": setup + call + teardown, and the
seconds JAX's monitoring events reported while the test ran in this process: "trace_s",
"lower_s", "compile_s" (XLA's compiles), "cache_load_s" (programs read from the persistent
compilation cache), "compiles" (their count), "slow_compiles" ([function name, seconds] of
each XLA compile over GPSJAX_SUITE_SLOW_S seconds, default 1), "worker" (xdist's name, or
"main"), "end_s" (the Unix time the test ended: the workers' schedule and idle tail)}. Work in the test's subprocesses (CLI children,
notebook kernels, the sharding child) counts in its wall time only.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace_s",
          "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
          "/jax/core/compile/backend_compile_duration": "compile_s",
          "/jax/compilation_cache/cache_retrieval_time_sec": "cache_load_s"}
SLOW_S = float(os.environ.get("GPSJAX_SUITE_SLOW_S", "1"))  # a compile named in its test's row
_now: dict = {}


def _listener(event: str, duration: float, **kwargs) -> None:
    name = EVENTS.get(event)
    if name is not None:
        _now[name] = _now.get(name, 0.0) + duration
        if name == "compile_s":
            _now["compiles"] = _now.get("compiles", 0) + 1
            if duration > SLOW_S:
                _now.setdefault("slow_compiles", []).append([str(kwargs.get("fun_name", "?")), duration])


def _path() -> Path:
    return Path(os.environ["GPSJAX_SUITE_PROFILE"]) / f"{os.environ.get('PYTEST_XDIST_WORKER', 'main')}.jsonl"


def pytest_configure(config):
    if "GPSJAX_SUITE_PROFILE" not in os.environ:
        raise pytest.UsageError("suite_profile: set GPSJAX_SUITE_PROFILE to the folder of its JSON lines")
    import jax.monitoring  # (here, after the conftest set XLA's flags)

    jax.monitoring.register_event_duration_secs_listener(_listener)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _now.clear()
    t0 = time.perf_counter()
    yield
    row = {"test": item.nodeid, "wall_s": time.perf_counter() - t0, **_now,
           "worker": os.environ.get("PYTEST_XDIST_WORKER", "main"), "end_s": time.time()}
    with _path().open("a") as f:
        f.write(json.dumps(row) + "\n")
