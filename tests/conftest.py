"""Shared test setup: float64 (via gpsjax), JAX's persistent compilation cache, and the
notebooks' helper module (notebooks/notebook_utils.py) on the path."""

import os
import sys
from pathlib import Path

import jax

import gpsjax  # noqa: F401  (turns on float64)

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(_REPO, "notebooks"))
_CACHE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache")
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


# The order pytest-xdist's loadfile hands out the files in: each worker takes the next file
# when it is (nearly) done with its own, so the long ones go first and the short ones fill
# in at the end. xdist would sort the files by their number of tests instead (its
# --loadscope-reorder, on by default), which put test_sharding in the middle and one long
# file last; pytest_configure turns that off so that this order holds.
# test_experiment (the longest) compiles the tiny configuration's programs first; the
# files that load them from the compilation cache (test_policy_io, the notebooks) come
# after the long test_sharding and test_rig, which the other worker runs meanwhile.
_ORDER = ("test_experiment.py", "test_sharding.py", "test_rig.py", "test_policy_io.py", "test_notebooks.py",
          "test_step_rule.py", "test_host.py", "test_gmm.py", "test_policy.py", "test_ilqg.py", "test_niw.py")


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):  # pytest-xdist
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_ORDER)}
    items.sort(key=lambda item: rank.get(item.path.name, len(_ORDER)))  # stable: the rest keep their order
