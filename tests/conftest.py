"""Shared test setup: float64 (via gpsjax), JAX's persistent compilation cache, and the
notebooks' helper module (notebooks/notebook_utils.py) on the path."""

import os
import sys

import jax

import gpsjax  # noqa: F401  (turns on float64)

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(_REPO, "notebooks"))
_CACHE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


# Files whose tests take longest (test_sharding's child process compiles GPS for 1 and 4
# devices, ~220 s on 2 cores) go first: pytest-xdist's loadfile hands out whole files in
# collection order, and a long file collected last ends the suite alone.
_FIRST = ("test_sharding.py",)


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: item.path.name not in _FIRST)  # stable: the rest keep their order
