"""Shared test setup: float64 (via gpsjax) and JAX's persistent compilation cache."""

import os

import jax

import gpsjax  # noqa: F401  (turns on float64)

_CACHE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
