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
