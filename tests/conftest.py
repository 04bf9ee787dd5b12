"""Shared test setup: float64 (via gpsjax), JAX's persistent compilation cache, and the
notebooks' helper module (notebooks/notebook_utils.py) on the path."""

import os
import sys
from pathlib import Path

# Two compile-time flags for the tests' programs: the suite is bound by compiling (tiny
# problems, each program run a few times).
# - LLVM's optimizations off (-O0): halves XLA's CPU compile of the GPS iteration (16 s -> 8 s
#   for the stand-in rig's, 58 s -> 37 s with the MJX rig's init and iteration) for a 3x
#   slower run (0.05 -> 0.14 s an iteration).
# - XLA:CPU's MLIR fusion emitters off (the older loop emitters): at -O0 the stand-in rig's
#   init + iteration compile in 8.9 s instead of 17.2 s, the MJX rig's tiny ones in 22 s
#   instead of 29 s; the whole suite on a cold cache took 459 s instead of 799 s (2 cores,
#   same machine, one after the other). At -O3 (pour.py's programs) it compiles slower
#   and runs slower, so only the tests use it.
# - LLVM's code generation in one piece, not split into parts for a thread pool: at -O0 the
#   split costs more than it saves, and the suite's two workers keep both cores busy anyway
#   (the tiny MJX init + iteration compile in 8.2-9.8 CPU-s instead of 9.6-13.5, three
#   alternating rounds, 2026-12-25).
# The numbers move by rounding only (1.6e-10 and 1e-11 relative after three tiny
# iterations). Set before JAX starts its backend, and in os.environ so that every
# subprocess (the CLI's children, the notebooks' kernels, the sharding child) compiles
# alike: XLA's flags are part of the compilation cache's key.
TEST_XLA_FLAGS = ("--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false "
                  "--xla_cpu_parallel_codegen_split_count=1")
if TEST_XLA_FLAGS not in os.environ.get("XLA_FLAGS", ""):  # (both flags, as one string)
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + TEST_XLA_FLAGS).strip()


def xla_flags_with_devices(n: int) -> str:
    """This process's XLA_FLAGS (the tests' compile flags above) plus n host CPU devices:
    for a subprocess that checks a run split over devices."""
    return f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={n}".strip()

import jax  # noqa: E402

import gpsjax  # noqa: F401  (turns on float64)

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(_REPO, "notebooks"))
_CACHE = os.path.join(_REPO, ".jax_cache")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

# JAX's cache key holds the cache folder's name (the compile options carry XLA's autotune
# cache path under it), so one program compiled with two folders is two entries. The CLI
# points the cache at its --cache-dir, by default ~/.cache/gpsjax/jax: a CLI call in a
# test would send this process's later compiles (other test files on the same worker, the
# notebooks' kernels, which get this folder) to keys no other process writes. The tests'
# CLI calls use this folder; subprocesses running the CLI pass --cache-dir _CACHE.
from gpsjax.experiment import cli as _cli  # noqa: E402

_cli.default_cache_dir = lambda: Path(_CACHE)
gpsjax.tune_gc()  # as the CLI does: tracing is about a third faster (its docstring)


def jaxpr_dependents(jaxpr, sources) -> set:
    """The variables of jaxpr (a jax.extend.core.Jaxpr) computed from any of sources (its
    input variables), following its equations' data flow; sources included."""
    import jax.extend.core

    depends = set(sources)
    for eqn in jaxpr.eqns:
        if any(v in depends for v in eqn.invars if not isinstance(v, jax.extend.core.Literal)):
            depends.update(eqn.outvars)
    return depends


def experiment_script(name: str):
    """experiments/<name>.py as a module (experiments/ is no package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"_exp_{name}", Path(_REPO) / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# How the files are shared between the two workers (`make test`: pytest-xdist's --dist
# loadgroup): each file is one group, as --dist loadfile would make it, except the files
# that run the tiny MJX configuration's programs (tests/test_experiment.py's): one process
# traces them once (build_programs caches them per process; the compilation cache shares
# only the compiled programs, and each process traces them again, about 15 s for init,
# iteration and evaluation on this 2-core machine; test_stored.py's rerun check loads what that
# process's build stored instead of tracing its own). xdist hands the groups out sorted by
# their number of tests (its --loadscope-reorder), so this one, the largest, starts first.
# (Forcing other orders made a clean clone's suite no faster, 2026-12-16.)
SHARED_PROCESS = {"test_experiment.py": "tiny_mjx_run", "test_policy_io.py": "tiny_mjx_run",
                  "test_sharding.py": "tiny_mjx_run", "test_stored.py": "tiny_mjx_run"}


def pytest_collection_modifyitems(config, items):
    import pytest

    for item in items:
        name = item.path.name
        item.add_marker(pytest.mark.xdist_group(SHARED_PROCESS.get(name, name)))
